"""What the benchmarks share: the measurement module and the region catalogue."""

from __future__ import annotations

import platform
import subprocess
import sys
import time

import pytest

from benchmarks import measure, regions


def test_the_stopwatch_tells_waiting_from_working():
    with measure.stopwatch() as waiting:
        time.sleep(0.05)
    assert waiting.wall_s >= 0.05 and waiting.cpu_s < 0.04
    with measure.stopwatch() as working:
        sum(i * i for i in range(300_000))
    assert working.cpu_s > 0 and working.wall_s > 0


def test_the_stopwatch_counts_the_children_that_finished_inside_it():
    burn = "import time\nend = time.process_time() + 0.2\nwhile time.process_time() < end: pass"
    with measure.stopwatch(own=False, children=True) as child:
        subprocess.run([sys.executable, "-c", burn], check=True)
    assert child.cpu_s >= 0.15 and child.wall_s >= child.cpu_s * 0.5


def test_ratio_compares_numbers_timings_and_the_medians_of_repeats():
    assert measure.ratio(3.0, 1.5) == 2.0
    assert measure.ratio(measure.Timing(wall_s=2.0, cpu_s=9.0), [1.0, 3.0, 100.0]) == pytest.approx(2 / 3)
    assert measure.median([5.0, 1.0, 3.0, 2.0]) == 2.5


def test_repeats_are_timed_after_their_warmup():
    calls = []
    seconds = measure.repeat_seconds(lambda: calls.append(1), repeats=4, warmup=2)
    assert len(calls) == 6 and len(seconds) == 4 and all(s >= 0 for s in seconds)


def test_the_header_names_the_machine_and_its_load():
    machine = measure.machine()
    assert machine.cores >= 1 and machine.cpu
    assert machine.header().startswith(f"{machine.cpu}, {machine.cores} cores, load average ")
    assert machine.header().endswith(" UTC")
    assert f", Python {platform.python_version()}" in machine.header()
    assert ("torch" in sys.modules) == (machine.torch is not None)


def test_every_region_is_in_one_catalogue_under_its_own_name():
    assert all(name == region.name for name, region in regions.REGIONS.items())
    assert {"banepa-xp", "naip-xt", "zanzibar-xp", "banepa-ss", "brighton"} <= set(regions.REGIONS)
    assert regions.LOOKS == ("banepa-ux", "banepa-hx", "banepa-mx", "banepa-px", "banepa-sx",
                             "banepa-wx", "banepa-ax", "banepa-ox", "banepa-rx")
    derived = [name for region in regions.REGIONS.values() for name in region.satellite
               if name.startswith("derived:")]
    assert len(derived) == len(set(derived))  # no two regions make the same raster


def test_a_map_is_shifted_by_its_satellite_version_or_its_look():
    assert regions.REGIONS["banepa-xp"].map_shift_m == regions.SATELLITE_SHIFT_M
    assert regions.REGIONS["banepa-ux"].map_shift_m == (-1.5, 1.0)
    assert regions.REGIONS["banepa-ss"].map_shift_m is None
    assert regions.REGIONS["naip-xt"].map_shift_m is None
