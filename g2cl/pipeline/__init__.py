"""Pipelines as a library: the resumable run folder, the steps, the presets and the reports.

The scripts in ``pipelines/`` are thin command lines over :func:`run_region`,
:func:`run_new_region` (a new region, no training: ``localise_region.py``) and
:func:`run_denseuav`; benchmarks and notebooks call the same functions::

    from g2cl.pipeline import RegionJob, run_region
    run_region(RegionJob(rasters=("sample/banepa_sample.tif",), out="runs/sample", preset="quick"))
"""

from .denseuav import DenseUAVJob, run_denseuav
from .new_region import NewRegionJob, run_new_region
from .presets import PRESETS, Preset
from .region import RegionJob, run_region
from .run import Run
from .steps import prepare_data

__all__ = ["DenseUAVJob", "NewRegionJob", "PRESETS", "Preset", "RegionJob", "Run", "prepare_data",
           "run_denseuav", "run_new_region", "run_region"]
