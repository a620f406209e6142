"""Benchmark scripts, each run from the repository root as `python -m benchmarks.NAME` (the
results: benchmarks/results/README.md); the tests import the modules they check
(`from benchmarks import ablation`), and the shared-data folder from `benchmarks.regions`."""
