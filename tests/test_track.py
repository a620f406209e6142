"""The flight filter: a 5-state chain against brute-force path sums and hand values, rejection
of an impossible fix, the speed bound, sequence inputs and `g2cl track` end to end."""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
import re
from pathlib import Path

import numpy as np
import pandas as pd
import pyogrio
import pytest
from click.testing import CliRunner
from pyproj import Geod

from g2cl.cli import main
from g2cl.position.emission import retrieval_likelihood
from g2cl.position.hmm import (
    ForwardFilter,
    StateGrid,
    TrackConfig,
    estimate,
    fix_likelihood,
    start_prior,
    track,
)
from g2cl.position.sequences import csv_sequence, photo_sequence
from geotiles.errors import InputError
from geotiles.geodesy import EARTH_RADIUS_M, haversine_m
from geotiles.index import read_index
from geotiles.photos import read_pose
from tests.test_evaluate import checkpoint, write_dataset  # noqa: F401 (a fixture)
from tests.test_photos import BRIGHTON, pil_position, write_photo

GEOD = Geod(ellps="WGS84")
METRE_DEG = math.degrees(1 / EARTH_RADIUS_M)  # degrees of longitude per metre on the equator


def chain(n=5, spacing=10.0):
    """n states on the equator ``spacing`` m apart; with a 15 m disc each reaches only +-1."""
    return StateGrid(np.arange(n) * spacing * METRE_DEG, np.zeros(n), spacing_m=spacing)


# 0.5 m/s for 1 s plus the cell diagonal (14.1 m) rounds up to a 15 m disc: +-1 state, not +-2.
CHAIN = TrackConfig(max_speed_m_s=0.5, confidence_radius_m=0.0, estimate_spacings=0.0,
                    falloff=None)


def chain_matrix(n=5):
    """The chain's transition by hand: uniform over self and the +-1 neighbours."""
    k = np.zeros((n, n))
    for i in range(n):
        reach = [j for j in (i - 1, i, i + 1) if 0 <= j < n]
        k[i, reach] = 1 / len(reach)
    return k


def brute_force(prior, k, likelihoods):
    """Filtered and smoothed marginals by summing over every path of states."""
    frames, n = likelihoods.shape
    filtered = np.zeros((frames, n))
    smoothed = np.zeros((frames, n))
    for path in itertools.product(range(n), repeat=frames):
        weight = prior[path[0]] * likelihoods[0, path[0]]
        for t in range(1, frames):
            weight *= k[path[t - 1], path[t]] * likelihoods[t, path[t]]
        smoothed[np.arange(frames), path] += weight
    for t in range(frames):  # filtering at t sees only the frames up to t
        for path in itertools.product(range(n), repeat=t + 1):
            weight = prior[path[0]] * likelihoods[0, path[0]]
            for s in range(1, t + 1):
                weight *= k[path[s - 1], path[s]] * likelihoods[s, path[s]]
            filtered[t, path[t]] += weight
    return (filtered / filtered.sum(axis=1, keepdims=True),
            smoothed / smoothed.sum(axis=1, keepdims=True))


def test_chain_kernel_is_the_hand_made_matrix():
    matrix, transposed = chain().kernel(0.5 + 10 * math.sqrt(2))
    assert matrix.toarray() == pytest.approx(chain_matrix())
    assert transposed.toarray() == pytest.approx(chain_matrix().T)
    # With a falloff the disc's (15 m) weights are exp(-d^2 / 2 (0.5 * 15)^2), row-normalised.
    sloped, _ = chain().kernel(0.5 + 10 * math.sqrt(2), falloff=0.5)
    near = math.exp(-0.5 * (10 / 7.5) ** 2)
    assert sloped.toarray()[0, :2] == pytest.approx([1 / (1 + near), near / (1 + near)])
    assert sloped.toarray()[2, 1:4] == pytest.approx(np.array([near, 1, near]) / (1 + 2 * near))


def test_five_state_chain_against_hand_values():
    # Frame 0 says state 0; frame 1 prefers state 1 three to one; frame 2 says state 2.
    likelihoods = np.array([[1, 0, 0, 0, 0], [1, 3, 1, 1, 1], [0, 0, 1, 0, 0]], float)
    result = track(chain(), likelihoods, [0.0, 1.0, 2.0], CHAIN)
    # Filtering: K^T e0 = [1/2, 1/2, 0, 0, 0]; times [1, 3, ...] -> [1/4, 3/4, 0, 0, 0];
    # K^T of that = [1/8 + 1/4, 1/8 + 1/4, 1/4, 0, 0] times [0, 0, 1, 0, 0] -> state 2.
    assert result.alphas[0] == pytest.approx([1, 0, 0, 0, 0])
    assert result.alphas[1] == pytest.approx([0.25, 0.75, 0, 0, 0])
    assert result.alphas[2] == pytest.approx([0, 0, 1, 0, 0])
    # Smoothing: state 2 at frame 2 is reachable only from state 1, so frame 1 was there.
    assert result.gammas[1] == pytest.approx([0, 1, 0, 0, 0])
    assert result.gammas[0] == pytest.approx([1, 0, 0, 0, 0])


def test_five_state_chain_against_brute_force_path_sums():
    rng = np.random.default_rng(3)
    likelihoods = rng.uniform(0.05, 1.0, (4, 5))
    prior = rng.uniform(0.1, 1.0, 5)
    result = track(chain(), likelihoods, [0.0, 1.0, 1.5, 2.5], CHAIN, prior=prior)
    filtered, smoothed = brute_force(prior / prior.sum(), chain_matrix(), likelihoods)
    assert result.alphas == pytest.approx(filtered, rel=1e-12)
    assert result.gammas == pytest.approx(smoothed, rel=1e-12)


def test_retrieval_likelihood_is_a_floored_softmax():
    likelihood = retrieval_likelihood(np.array([[0.9, 0.8, 0.5]]), temperature=0.1, floor=0.01)
    softmax = np.exp([0.0, -1.0, -4.0]) / np.exp([0.0, -1.0, -4.0]).sum()
    assert likelihood[0] == pytest.approx(0.99 * softmax + 0.01 / 3)


def square_grid(n=12, spacing=20.0, lon0=85.52, lat0=27.63):
    """An n x n grid ``spacing`` m apart placed with geodesic steps; (grid, east, north)."""
    east, north = (a.ravel() for a in np.meshgrid(np.arange(n) * spacing, np.arange(n) * spacing))
    lon, lat, _ = GEOD.fwd(np.full(east.size, lon0), np.full(east.size, lat0),
                           np.degrees(np.arctan2(east, north)), np.hypot(east, north))
    return StateGrid(lon, lat, spacing_m=spacing), east, north


def test_a_far_wrong_fix_is_rejected_and_does_not_move_the_track():
    grid, east, north = square_grid()
    rng = np.random.default_rng(0)
    # The UAV flies east along the bottom row, one state (20 m) every 4 s (5 m/s).
    truth = [int(np.flatnonzero((north == 0) & (east == 20 * k))[0]) for k in range(8)]
    similarities = rng.uniform(0.2, 0.4, (8, len(grid)))
    similarities[np.arange(8), truth] = 0.8
    wrong = int(np.flatnonzero((north == 220) & (east == 220))[0])  # 280 m away, far corner
    similarities[5, wrong] = 0.95  # frame 5's retrieval is confidently wrong
    config = TrackConfig(max_speed_m_s=10.0, temperature=0.1)
    likelihoods = retrieval_likelihood(similarities, config.temperature, config.floor)
    result = track(grid, likelihoods, np.arange(8) * 4.0, config,
                   raw=similarities.argmax(axis=1))
    assert result.raw[5] == wrong
    assert result.rejected.tolist() == [False] * 5 + [True] + [False] * 2
    true_lonlat = np.column_stack([grid.lon[truth], grid.lat[truth]])
    for positions in (result.filtered, result.smoothed):
        errors = haversine_m(positions[:, 0], positions[:, 1], *true_lonlat.T)
        assert errors[1:].max() < 10.0  # frame 0 alone has no motion to lean on


@pytest.mark.parametrize("falloff", [None, 0.5])
def test_the_speed_bound_holds_and_widens_with_the_gap(falloff):
    grid, east, north = square_grid(n=15)
    start = int(np.flatnonzero((east == 0) & (north == 0))[0])
    far = int(np.flatnonzero((east == 280) & (north == 280))[0])
    config = TrackConfig(max_speed_m_s=10.0, temperature=0.1, start_sigma_m=1.0, falloff=falloff)
    prior = start_prior(grid, grid.lon[start], grid.lat[start], config)
    assert prior[start] == 1.0  # the 3-sigma cut leaves the start alone
    pulling_away = np.full(len(grid), 1e-6)
    pulling_away[far] = 1.0  # every frame's emission points to the far corner
    for gap in (1.0, 4.0, 10.0):
        online = ForwardFilter(grid, config, prior)
        online.update(np.ones(len(grid)), 0.0)
        posterior = online.update(pulling_away, gap).posterior
        reach = haversine_m(grid.lon[start], grid.lat[start], grid.lon, grid.lat)
        bound = 10.0 * gap + 20.0 * math.sqrt(2)
        quantum = 20.0 / 4  # kernel radii round up to a quarter spacing
        assert posterior[reach > bound + quantum].sum() == 0.0
        # The mass reaches as far as the bound lets it: the states within the disc's last
        # ring (one cell diagonal) hold some.
        assert posterior[reach > bound - 20.0 * math.sqrt(2)].sum() > 0.0
        if falloff is None:  # a flat emission inside the disc leaves the disc flat
            moved = reach[posterior > 0.5 * posterior.max()].max()
            assert moved > bound - 20.0 * math.sqrt(2)


def test_long_gaps_are_split_into_steps_that_still_reach_the_bound():
    grid, _, _ = square_grid(n=4)
    config = TrackConfig(max_speed_m_s=10.0, temperature=0.1, max_row_states=10)
    steps = grid.transition_steps(100.0, config)
    assert len(steps) > 1
    one_radius = 1000.0 / len(steps) + 20.0 * math.sqrt(2)
    assert len(steps) * one_radius >= 1000.0 + 20.0 * math.sqrt(2)


def test_fix_likelihood_is_a_gaussian_in_metres():
    grid, _, _ = square_grid(n=3)
    likelihood = fix_likelihood(grid, grid.lon[0], grid.lat[0], sigma_m=20.0)
    sphere = Geod(a=EARTH_RADIUS_M, b=EARTH_RADIUS_M)  # the project's metres: the mean sphere
    distance = sphere.inv(np.full(9, grid.lon[0]), np.full(9, grid.lat[0]), grid.lon, grid.lat)[2]
    assert likelihood == pytest.approx(np.exp(-0.5 * (distance / 20.0) ** 2), rel=1e-6)


def test_a_registered_fix_pulls_the_track_onto_it_by_hand():
    # Frame 0 says state 0 (x = 0 m); frame 1's retrieval is flat, its fix says x = 12 m with
    # sigma 2 m. The prediction is [1/2, 1/2, 0, 0, 0]; a cell's fix sigma is
    # hypot(2, 10 / sqrt 12): its variance 4 + 100 / 12.
    config = dataclasses.replace(CHAIN, estimate_spacings=1.5)
    likelihoods = np.array([[1, 0, 0, 0, 0], [1, 1, 1, 1, 1]], float)
    fixes = np.array([[np.nan] * 3, [12 * METRE_DEG, 0.0, 2.0]])
    variance = 4 + 100 / 12
    q = math.exp(-0.5 * (144 - 4) / variance)  # state 0 (12 m off) against state 1 (2 m off)
    result = track(chain(), likelihoods, [0.0, 1.0], config, fixes=fixes)
    assert result.fix_used.tolist() == [False, True]
    assert result.alphas[1] == pytest.approx([q / (1 + q), 1 / (1 + q), 0, 0, 0])
    # The mode (state 1) agrees with the fix, and so do states 0 and 2: each lies within
    # 10 / sqrt 2 + 3 sigma = 13.1 m of it. All the neighbourhood's mass counts at the fix.
    assert result.filtered_on_fix.tolist() == [False, True]
    assert result.filtered[1, 0] / METRE_DEG == pytest.approx(12.0, abs=1e-6)
    assert result.smoothed[1] == pytest.approx(result.filtered[1])
    # Without the fix the flat frame leaves the track between states 0 and 1.
    alone = track(chain(), likelihoods, [0.0, 1.0], config)
    assert alone.filtered[1, 0] / METRE_DEG == pytest.approx(5.0, abs=1e-6)
    assert not alone.fix_used.any() and not alone.filtered_on_fix.any()


def test_a_fix_weighs_only_the_locations_that_agree_and_only_when_the_mode_does():
    grid = chain()
    marginal = np.array([0.0, 0.1, 0.0, 0.9, 0.0])
    config = dataclasses.replace(CHAIN, estimate_spacings=2.5)  # neighbourhood: states 1-4
    position, _, on_fix = estimate(grid, marginal, config)
    assert not on_fix and position[0] / METRE_DEG == pytest.approx(0.1 * 10 + 0.9 * 30)
    # A location agrees with a fix of sigma 2 m within 10 / sqrt 2 + 6 = 13.1 m of it. Fix at
    # 33 m: the mode (state 3) agrees and counts at the fix, state 1 (23 m) stays at 10 m.
    position, _, on_fix = estimate(grid, marginal, config, fix=(33 * METRE_DEG, 0.0, 2.0))
    assert on_fix and position[0] / METRE_DEG == pytest.approx(0.1 * 10 + 0.9 * 33, abs=1e-6)
    # Fix at 12 m: the mode is 18 m from it: they disagree, the grid estimate stands.
    position, _, on_fix = estimate(grid, marginal, config, fix=(12 * METRE_DEG, 0.0, 2.0))
    assert not on_fix and position[0] / METRE_DEG == pytest.approx(0.1 * 10 + 0.9 * 30, abs=1e-6)


def test_a_far_wrong_registered_fix_is_rejected_by_the_speed_bound():
    grid, east, north = square_grid()
    rng = np.random.default_rng(1)
    # East along the bottom row, 20 m every 4 s; every frame registers 3 m east of its state.
    truth = [int(np.flatnonzero((north == 0) & (east == 20 * k))[0]) for k in range(8)]
    similarities = rng.uniform(0.2, 0.4, (8, len(grid)))
    similarities[np.arange(8), truth] = 0.8
    fixes = np.array([(*GEOD.fwd(grid.lon[s], grid.lat[s], 90.0, 3.0)[:2], 2.0) for s in truth])
    corner = int(np.flatnonzero((north == 220) & (east == 220))[0])  # 280 m away
    fixes[5, :2] = grid.lon[corner], grid.lat[corner]
    config = TrackConfig(max_speed_m_s=10.0, temperature=0.1)
    result = track(grid, retrieval_likelihood(similarities, config.temperature, config.floor),
                   np.arange(8) * 4.0, config, fixes=fixes)
    assert result.fix_used.tolist() == [True] * 5 + [False] + [True] * 2
    assert not result.rejected.any()  # retrieval's own top-1 was right throughout
    right = np.array([GEOD.fwd(grid.lon[s], grid.lat[s], 90.0, 3.0)[:2] for s in truth])
    for track_estimate, on_fix in ((result.filtered, result.filtered_on_fix),
                                   (result.smoothed, result.smoothed_on_fix)):
        errors = haversine_m(*track_estimate.T, *right.T)
        used = result.fix_used
        assert on_fix.tolist() == used.tolist()
        assert errors[used].max() < 0.05  # on the registered fixes, below the 20 m grid
        assert errors[5] < 10.0  # the wrong fix did not drag frame 5 toward the corner


def test_where_the_grid_is_coarse_a_fix_the_last_one_cannot_reach_is_rejected_unless_outvoted():
    """naip-xt's case: cells 160 m apart, a frame every 5 s at 15 m/s (max 20 m/s). A fix
    450 m off lies within the grid's reach, but not within the last fix's: 100 m plus 3 sigma."""
    grid, _, _ = square_grid(n=12, spacing=160.0)

    def at(east, north, sigma=3.0):
        lon, lat, _ = GEOD.fwd(grid.lon[0], grid.lat[0], math.degrees(math.atan2(east, north)),
                               math.hypot(east, north))
        return (lon, lat, sigma)

    config = TrackConfig(max_speed_m_s=20.0, temperature=0.1)
    times, flat = np.arange(8) * 5.0, np.ones((8, len(grid)))
    fixes = np.array([at(100 + 75 * k, 320) for k in range(8)])
    fixes[4] = at(400, 770)  # 456 m from frame 3's fix
    online = ForwardFilter(grid, config)
    for k in range(4):
        online.update(flat[k], times[k], fix=fixes[k])
    assert not online._impossible(online.predict(times[4]), *fixes[4, :2])  # the grid's gate: in
    result = track(grid, flat, times, config, fixes=fixes)
    assert result.fix_used.tolist() == [True] * 4 + [False] + [True] * 3
    truth = np.array([at(100 + 75 * k, 320) for k in range(8)])
    errors = haversine_m(*result.filtered.T, *truth[:, :2].T)
    assert errors[result.fix_used].max() < 3.0  # on the fixes, within their sigma
    assert errors[4] < 160.0 < 300.0 < haversine_m(*result.filtered[4], *fixes[4, :2])
    # A wrong first fix (200 m north) accepted for want of anything before it: frame 1 is out
    # of its reach and rejected, frame 2 (out of its reach too) agrees with frame 1 and is
    # used; frame 3 is within reach of frame 2.
    fixes = np.array([at(100 + 75 * k, 320) for k in range(8)])
    fixes[0] = at(100, 520)
    result = track(grid, flat, times, config, fixes=fixes)
    assert result.fix_used.tolist() == [True, False] + [True] * 6
    assert haversine_m(*result.filtered[2:].T, *truth[2:, :2].T).max() < 3.0


def test_frame_times_must_increase_and_a_sequence_needs_two_frames():
    grid = chain()
    with pytest.raises(ValueError, match="increase"):
        track(grid, np.ones((3, 5)), [0.0, 2.0, 2.0], CHAIN)
    with pytest.raises(ValueError, match="at least two frames"):
        track(grid, np.ones((1, 5)), [0.0], CHAIN)


def write_frames_csv(path: Path, rows: list[str]) -> Path:
    path.write_text("\n".join(rows) + "\n")
    return path


def test_csv_sequence_reads_optional_columns_and_refuses_bad_ones(tmp_path):
    for name in ("a.jpg", "b.jpg"):
        write_photo(tmp_path / name)
    good = csv_sequence(write_frames_csv(tmp_path / "f.csv",
                                         ["path,time_s,heading_deg", "a.jpg,0,10", "b.jpg,1.5,"]))
    assert good.time_s.tolist() == [0.0, 1.5]
    assert good.heading_deg[0] == 10.0 and np.isnan(good.heading_deg[1])
    assert good.images == [(tmp_path / "a.jpg").resolve(), (tmp_path / "b.jpg").resolve()]
    cases = {
        "lacks the column(s) time_s": ["path,heading_deg", "a.jpg,0", "b.jpg,1"],
        "times do not increase": ["path,time_s", "a.jpg,3", "b.jpg,3"],
        "has 1 frame(s)": ["path,time_s", "a.jpg,0"],
        "non-number on line 3": ["path,time_s", "a.jpg,0", "b.jpg,soon"],
    }
    for message, rows in cases.items():
        with pytest.raises(InputError, match=re.escape(message)):
            csv_sequence(write_frames_csv(tmp_path / "bad.csv", rows))


def test_photos_without_a_time_are_refused_unless_ordered_by_name(tmp_path):
    import PIL.Image

    folder = tmp_path / "flight"
    folder.mkdir()
    for k, name in enumerate(["b.jpg", "a.jpg"]):
        exif = PIL.Image.Exif()
        exif[0x8825] = {1: "N", 2: (45.0, 0.0, float(k)), 3: "E", 4: (7.0, 0.0, 0.0)}
        PIL.Image.new("RGB", (40, 30)).save(folder / name, exif=exif)
    with pytest.raises(InputError, match="no EXIF DateTimeOriginal"):
        photo_sequence(folder)
    ordered = photo_sequence(folder, interval_s=2.0)
    assert ordered.frame_ids == ["a.jpg", "b.jpg"] and ordered.time_s.tolist() == [0.0, 2.0]
    # write_photo's EXIF DateTimeOriginal is "2021:05:06 10:11:12".
    timed = read_pose(write_photo(tmp_path / "timed.jpg", lon=7.0, lat=45.0))
    assert timed.taken_at == "2021-05-06T10:11:12"


def test_cli_bad_csv_fails_in_one_line_and_leaves_nothing(tmp_path):
    write_photo(tmp_path / "a.jpg")
    frames = write_frames_csv(tmp_path / "f.csv", ["path,heading_deg", "a.jpg,0"])
    out = tmp_path / "track"
    result = CliRunner().invoke(main, ["track", "--checkpoint", str(tmp_path / "none.pt"),
                                       "--index", str(tmp_path), "--frames", str(frames),
                                       "--out", str(out)])
    assert result.exit_code == 1
    assert result.output.strip().count("\n") == 0 and "lacks the column(s) time_s" in result.output
    assert not out.exists()


def test_cli_register_k_below_one_fails_in_one_line_and_leaves_nothing(tmp_path):
    write_photo(tmp_path / "a.jpg")
    write_photo(tmp_path / "b.jpg")
    frames = write_frames_csv(tmp_path / "f.csv", ["path,time_s", "a.jpg,0", "b.jpg,1"])
    out = tmp_path / "track"
    result = CliRunner().invoke(main, ["track", "--checkpoint", str(tmp_path / "none.pt"),
                                       "--index", str(tmp_path), "--frames", str(frames),
                                       "--out", str(out), "--register", "--register-k", "0"])
    assert result.exit_code == 1
    assert result.output.strip().count("\n") == 0
    assert "'--register-k': 0 is not in the range 1<=x<=100" in result.output
    assert not out.exists()


@pytest.mark.slow
def test_cli_track_writes_every_output_for_a_csv_of_frames(tmp_path, checkpoint):  # noqa: F811
    import torch

    torch.set_num_threads(1)
    dataset = write_dataset(tmp_path / "data")
    frames = write_frames_csv(tmp_path / "data" / "frames.csv", [
        "path,time_s,heading_deg,altitude_m", "uav_L0_80.jpg,0,0,80", "uav_L1_80.jpg,2,0,80",
        "uav_L0_100.jpg,4,0,100"])
    out = tmp_path / "track"
    args = ["track", "--checkpoint", str(checkpoint), "--index", str(dataset), "--frames",
            str(frames), "--out", str(out), "--device", "cpu", "-q"]
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 0, result.output
    table = pd.read_csv(out / "track.csv")
    assert table["frame_id"].tolist() == ["uav_L0_80.jpg", "uav_L1_80.jpg", "uav_L0_100.jpg"]
    layers = dict(pyogrio.list_layers(out / "track.gpkg"))
    assert set(layers) == {"frames", "tracks"}
    tracks = pyogrio.read_dataframe(out / "track.gpkg", layer="tracks")
    assert sorted(tracks["estimate"]) == ["filtered", "raw", "smoothed"]  # no truth in a CSV
    gpx = pyogrio.read_dataframe(out / "track.gpx", layer="track_points")
    named = pyogrio.read_dataframe(out / "track.gpx", layer="tracks")["name"].tolist()
    assert named == ["frames raw", "frames filtered", "frames smoothed"]  # the CSV's stem
    assert len(gpx) == 9 and gpx["ele"].tolist() == [80.0, 80.0, 100.0] * 3
    # No clock time in a CSV: each point's time is its seconds since the first frame, from 1970.
    assert (gpx["time"] - pd.Timestamp(0, tz="UTC")).dt.total_seconds().tolist() == [0, 2, 4] * 3
    assert set(table["smoothed_stage"]) <= {"filter", "none"}  # no fixes, no calibration
    assert (out / "track.png").read_bytes()[:4] == b"\x89PNG"
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["frames"] == 3 and metrics["stage"].startswith("retrieval")
    again = CliRunner().invoke(main, args)
    assert again.exit_code == 1 and "already exists; pass --overwrite" in again.output


@pytest.mark.slow
@pytest.mark.shared_data
@pytest.mark.skipif(not BRIGHTON.is_dir(), reason=f"real drone photos absent ({BRIGHTON})")
def test_brighton_photos_are_tracked_in_exif_time_order(tmp_path, checkpoint):  # noqa: F811
    """Structure, not quality (the encoder here is random): EXIF time order, GPS truth, files."""
    import torch

    from geotiles.cli import main as geotiles_main

    torch.set_num_threads(1)
    sequence = photo_sequence(BRIGHTON)
    assert sequence.frame_ids == [f"DJI_00{k}.JPG" for k in range(18, 36)]
    assert sequence.time_s[:3].tolist() == [0.0, 7.0, 14.0] and sequence.time_s[-1] == 124.0
    data = tmp_path / "data"
    cut = CliRunner().invoke(geotiles_main, [
        "cut", str(BRIGHTON / "brighton_pointcloud_rgb_0p1m.tif"), "--size", "28", "--spacing",
        "5", "--tile-px", "32", "--scales", "1", "--max-nodata", "0.3", "--out", str(data), "-q"])
    assert cut.exit_code == 0, cut.output
    out = tmp_path / "track"
    result = CliRunner().invoke(main, [
        "track", "--checkpoint", str(checkpoint), "--index", str(data), "--photos",
        str(BRIGHTON), "--out", str(out), "--max-speed", "4", "--device", "cpu", "-q"])
    assert result.exit_code == 0, result.output
    table = pd.read_csv(out / "track.csv")
    for photo, row in zip(sorted(BRIGHTON.glob("DJI_*.JPG")), table.itertuples()):
        assert (row.true_lon, row.true_lat) == pytest.approx(pil_position(photo), abs=1e-7)
    gpx = pyogrio.read_dataframe(out / "track.gpx", layer="track_points")
    assert len(gpx) == 3 * 18  # raw, filtered and smoothed tracks
    # Each point's time is the photo's own EXIF DateTimeOriginal (local: no zone is written).
    exif = [read_pose(p, require_gps=False).taken_at for p in sorted(BRIGHTON.glob("DJI_*.JPG"))]
    assert [t.isoformat() for t in gpx["time"][:18]] == exif
    assert table["time"].tolist() == exif
    metrics = json.loads((out / "metrics.json").read_text())
    assert set(metrics["sequences"]["brighton_uav"]) == {"raw", "filtered", "smoothed"}


def flown_scene(tmp_path: Path, *fly: str) -> Path:
    """test_register's ground (240 m at 0.3 m) cut into 50 m tiles 50 m apart, with the flights
    of `geotiles fly` ``fly`` flown over it from 50 m up; one thread for torch."""
    import torch
    from rasterio.transform import from_origin

    from geotiles.cli import main as geotiles_main
    from tests.rasters import write_raster
    from tests.test_register import UTM, X0, Y0, scene

    torch.set_num_threads(1)
    ortho = write_raster(tmp_path / "ortho.tif", scene(0), UTM, from_origin(X0, Y0, 0.3, 0.3))
    data = tmp_path / "data"
    for args in (["cut", str(ortho), "--size", "50", "--spacing", "50", "--tile-px", "160",
                  "--scales", "1", "--out", str(data), "-q"],
                 ["fly", str(ortho), "--out", str(data), "--hfov", "72", "--altitude", "50",
                  "--speed", "8", *fly]):
        result = CliRunner().invoke(geotiles_main, args)
        assert result.exit_code == 0, result.output
    return data


@pytest.mark.slow
def test_cli_tracks_the_flights_of_an_index_with_registration(tmp_path, checkpoint):  # noqa: F811
    """`geotiles cut`, `split`, `fly`, then `g2cl track --register` on the index's own flights:
    the registration columns, and registered fixes that land where the simulator put the UAV."""
    data = flown_scene(tmp_path, "--pattern", "random", "--frames", "4", "--flights", "2")
    out = tmp_path / "track"
    result = CliRunner().invoke(main, ["track", "--checkpoint", str(checkpoint), "--index",
                                       str(data), "--out", str(out), "--device", "cpu",
                                       "--register", "--register-k", "16"])
    assert result.exit_code == 0, result.output
    metrics = json.loads((out / "metrics.json").read_text())
    assert sorted(metrics["sequences"]) == ["random-s0:000", "random-s0:001"]
    assert metrics["stage"] == "retrieval + registered fixes"
    tracks = pyogrio.read_dataframe(out / "track.gpkg", layer="tracks")
    assert sorted(tracks["estimate"]) == sorted(["raw", "filtered", "smoothed", "true"] * 2)
    table = pd.read_csv(out / "track.csv")
    frames = read_index(data).tiles.set_index("tile_id")
    truth = frames.loc[table["frame_id"], ["lon", "lat"]].to_numpy()
    assert table[["true_lon", "true_lat"]].to_numpy() == pytest.approx(truth)
    # Every tile is registered against (16 of 16), so each frame registers however poor the
    # untrained encoder's retrieval, and the filter must follow the fixes, not the retrieval.
    registered = table["registered"].to_numpy(bool)
    assert registered.all(), table["registered_failure"].tolist()
    block = metrics["registration"]
    assert (block["k"], block["sigma_m"], block["frames_registered"]) == (16, 2.0, len(table))
    assert block["fixes_used"] == table["source"].eq("registered").sum() == len(table)
    assert not table["fix_rejected"].any() and (table["registered_inliers"] >= 12).all()
    assert (table["registration_ms"] > 0).all()
    assert table["filtered_on_fix"].all() and table["smoothed_on_fix"].all()
    # The fixes are as good as registration (the tiles come from the views' own ortho); the
    # estimates keep the posterior mass of the locations 50 m off that disagree with the fix
    # (a few per cent under an untrained encoder), so they sit a little off it, far below the
    # grid's 50 m.
    for name, bound in (("registered", 1.0), ("filtered", 5.0), ("smoothed", 5.0)):
        errors = haversine_m(table[f"{name}_lon"], table[f"{name}_lat"], table["true_lon"],
                             table["true_lat"])
        assert errors.max() < bound, (name, errors)
    raw = haversine_m(table["raw_lon"], table["raw_lat"], table["true_lon"], table["true_lat"])
    assert raw.max() > 20.0  # retrieval alone was wrong: the fixes did the work
    # The same with the map from a gallery of this index: the index then lends its flights and
    # its tiles' images; only the frames are embedded.
    gallery = tmp_path / "gallery"
    for args in (["gallery", "build", "--checkpoint", str(checkpoint), "--index", str(data),
                  "--out", str(gallery), "-q"],
                 ["track", "--checkpoint", str(checkpoint), "--index", str(data), "--gallery",
                  str(gallery), "--out", str(tmp_path / "track-gallery"), "--device", "cpu",
                  "--register", "--register-k", "16", "-q"]):
        result = CliRunner().invoke(main, args)
        assert result.exit_code == 0, result.output
    from_gallery = pd.read_csv(tmp_path / "track-gallery" / "track.csv")
    pd.testing.assert_frame_equal(from_gallery.drop(columns="registration_ms"),
                                  table.drop(columns="registration_ms"), check_exact=True)


@pytest.mark.slow
def test_cli_track_with_a_gallery_gives_the_index_track(tmp_path, checkpoint):  # noqa: F811
    """`--gallery` embeds only the frames: the same raw fixes and tracks as `--index`, which
    embeds the map at every call; under onnxruntime the same within float tolerance."""
    import torch

    from g2cl.model.checkpoint import load_model
    from g2cl.model.embed import embed_images

    torch.set_num_threads(1)
    dataset = write_dataset(tmp_path / "data")
    names = ["uav_L0_80.jpg", "uav_L1_80.jpg", "uav_L0_100.jpg"]
    frames = write_frames_csv(tmp_path / "data" / "frames.csv", [
        "path,time_s,heading_deg", *(f"{name},{2 * k},0" for k, name in enumerate(names))])
    gallery = tmp_path / "gallery"
    built = CliRunner().invoke(main, ["gallery", "build", "--checkpoint", str(checkpoint),
                                      "--index", str(dataset), "--out", str(gallery), "-q"])
    assert built.exit_code == 0, built.output

    def run(name, *source):
        out = tmp_path / f"track-{name}"
        result = CliRunner().invoke(main, ["track", "--checkpoint", str(checkpoint), *source,
                                           "--frames", str(frames), "--out", str(out),
                                           "--device", "cpu", "-q"])
        assert result.exit_code == 0, result.output
        return pd.read_csv(out / "track.csv"), json.loads((out / "metrics.json").read_text())

    by_index, _ = run("index", "--index", str(dataset))
    by_gallery, metrics = run("gallery", "--gallery", str(gallery))
    by_onnx, onnx_metrics = run("onnx", "--gallery", str(gallery), "--engine", "onnx")
    with_index, _ = run("both", "--gallery", str(gallery), "--index", str(dataset))
    onnx_index, _ = run("onnx-index", "--index", str(dataset), "--engine", "onnx")
    assert (metrics["gallery"], metrics["index"], metrics["engine"]) == (str(gallery), None, "torch")
    assert onnx_metrics["engine"] == "onnx"
    # Independent truth for the raw fixes: the frames' best location by brute-force cosine.
    encoder, _ = load_model(checkpoint)
    features = embed_images(encoder, [dataset / name for name in names], image_size=32,
                            headings=np.zeros(3)).numpy()  # the CSV's headings
    saved = np.load(gallery / "embeddings.npy")
    locations = pd.read_csv(gallery / "tiles.csv")["location_id"].to_numpy()
    assert by_gallery["raw_location_id"].tolist() == locations[(features @ saved.T).argmax(1)].tolist()
    positions = [f"{estimate}_{axis}" for estimate in ("raw", "filtered", "smoothed")
                 for axis in ("lon", "lat")]
    confidences = ["filtered_confidence", "smoothed_confidence"]
    pd.testing.assert_frame_equal(by_gallery, by_index, check_exact=True)
    pd.testing.assert_frame_equal(with_index, by_index, check_exact=True)
    for onnx in (by_onnx, onnx_index):
        assert onnx["raw_location_id"].tolist() == by_index["raw_location_id"].tolist()
        np.testing.assert_allclose(onnx[positions], by_index[positions], rtol=0, atol=1e-8)
        np.testing.assert_allclose(onnx[confidences], by_index[confidences], rtol=0, atol=1e-4)
        assert onnx["rejected"].tolist() == by_index["rejected"].tolist()


@pytest.mark.slow
def test_cli_tracks_a_flight_whose_compass_lies(tmp_path, checkpoint):  # noqa: F811
    """A lawnmower flight whose compass is 25 deg off and reversed on every second leg: with
    the default prior (15 deg, flips covered) registration measures the true heading, carries
    it along the legs and places every frame; trusting the compass (--heading-sigma 1, no
    flips) registers none of the frames of the reversed legs."""
    from geotiles.index import read_index as read

    data = flown_scene(tmp_path, "--legs", "2", "--leg-length", "60", "--leg-spacing", "40",
                       "--compass-offset", "25", "--compass-flip-every", "2")
    frames = read(data).uav().set_index("tile_id")
    tables = {}
    for name, extra in (("prior", []), ("trusted", ["--heading-sigma", "1", "--no-heading-flips"])):
        out = tmp_path / name
        result = CliRunner().invoke(main, ["track", "--checkpoint", str(checkpoint), "--index",
                                           str(data), "--out", str(out), "--device", "cpu",
                                           "--register", "--register-k", "16", "-q", *extra])
        assert result.exit_code == 0, result.output
        tables[name] = pd.read_csv(out / "track.csv")
    table = tables["prior"]
    truth = frames.loc[table["frame_id"], "heading_deg"].to_numpy()
    compass = frames.loc[table["frame_id"], "compass_deg"].to_numpy()
    reversed_leg = np.abs((compass - truth + 180) % 360 - 180) > 90
    assert reversed_leg.any() and table["registered"].all(), table["registered_failure"].tolist()
    measured = table["registered_heading_deg"].to_numpy()
    assert np.abs((measured - truth + 180) % 360 - 180).max() < 2.0
    errors = haversine_m(table["smoothed_lon"], table["smoothed_lat"], table["true_lon"],
                         table["true_lat"])
    assert errors.max() < 5.0
    assert not tables["trusted"]["registered"].to_numpy()[reversed_leg].any()
    metrics = json.loads((tmp_path / "prior" / "metrics.json").read_text())
    assert metrics["heading_prior"] == {"sigma_deg": 15.0, "flips": True, "turns": 4,
                                        "unknown": False}


def test_carried_anchors_are_the_nearest_registered_frame_within_reach_by_hand():
    from g2cl.position.frame_registration import carried_anchors

    time_s = np.array([0.0, 5.0, 10.0, 12.0, 20.0, 40.0, 45.0])
    registered = np.array([True, False, False, True, False, False, False])
    tried = np.array([False, False, False, False, False, False, True])
    # Frame 1: 0 at 5 s, 3 at 7 s; frame 2: 3 (2 s) before 0 (10 s); frame 4: 3, a frame
    # away; frame 5: two frames from 3, within reach 2 but not 1; frame 6 was tried.
    assert carried_anchors(time_s, registered, tried, 2).tolist() == [-1, 0, 3, -1, 3, 3, -1]
    assert carried_anchors(time_s, registered, tried, 1).tolist() == [-1, 0, 3, -1, 3, -1, -1]
    assert carried_anchors(time_s, np.zeros(7, bool), tried, 2).tolist() == [-1] * 7


@pytest.mark.slow
def test_a_frame_whose_top_tile_misses_registers_around_its_neighbours_fix(tmp_path, checkpoint):  # noqa: F811
    """With one candidate per frame (--register-k 1) the untrained encoder's top tile misses
    some frames; carried from a registered neighbour, each is registered again against the
    best tile it can have reached, and lands where the simulator put it. --carry-frames 0
    turns it off."""
    data = flown_scene(tmp_path, "--pattern", "random", "--frames", "6", "--flights", "2")
    tables = {}
    for name, extra in (("carry", []), ("off", ["--carry-frames", "0"])):
        result = CliRunner().invoke(main, ["track", "--checkpoint", str(checkpoint), "--index",
                                           str(data), "--out", str(tmp_path / name), "--device",
                                           "cpu", "--register", "--register-k", "1", "-q", *extra])
        assert result.exit_code == 0, result.output
        tables[name] = pd.read_csv(tmp_path / name / "track.csv")
    carry, off = tables["carry"], tables["off"]
    assert not off["position_carried"].any()
    carried = carry["position_carried"].to_numpy(bool)
    assert carried.any() and not off["registered"].to_numpy(bool)[carried].any()
    assert (carry["registered"] == off["registered"] | carry["position_carried"]).all()
    errors = haversine_m(carry["registered_lon"], carry["registered_lat"], carry["true_lon"],
                         carry["true_lat"])
    assert errors[carry["registered"].to_numpy(bool)].max() < 1.0
    settings = json.loads((tmp_path / "off" / "metrics.json").read_text())["settings"]
    assert settings["carry_frames"] == 0
