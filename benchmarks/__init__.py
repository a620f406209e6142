"""Benchmark scripts, run as `python benchmarks/NAME.py`; a package only so the tests can import
the ones they check (`from benchmarks import ablation`)."""
