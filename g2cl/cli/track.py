"""`g2cl track`: position every frame of a flight with a Bayesian filter over the location grid."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import click

from geotiles.cli import options
from geotiles.cli.settings import pop_settings, setting_options
from geotiles.limits import MAX_GROUND_M

from ..position.settings import REGISTERED_SIGMA_M, TrackConfig
from . import model_options as opts
from .maps import open_map

# Photos ordered by name: from a 1000 Hz burst to one a day.
MIN_INTERVAL_S, MAX_INTERVAL_S = 1e-3, 86_400.0


@click.command(cls=options.Command, short_help="Position a whole flight: filtered and smoothed tracks.")
@opts.model_option(required=False, extra=opts.GALLERY_OR_BASE_DEFAULT)
@opts.index_option(required=False, help="Dataset directory: its satellite tiles are embedded at every "
                                    "call (unless --gallery), its simulated flights tracked.")
@click.option("--gallery", "gallery_dir", type=click.Path(path_type=Path), default=None,
              help="A gallery from g2cl gallery build: only the frames are embedded. With "
                   "--index, the gallery's own index (its flights, its tiles' images).")
@click.option("--out", "out_dir", required=True, type=click.Path(file_okay=False, path_type=Path),
              help="Folder for track.csv, track.gpkg, track.gpx, track.png and metrics.json.")
@click.option("--sequence", "sequence_ids", multiple=True,
              help="A simulated flight of --index (repeatable) [default: every flight there].")
@click.option("--photos", "photo_dir", type=click.Path(file_okay=False, path_type=Path),
              help="A folder of drone photos, ordered by EXIF time, instead of simulated flights. "
                   "GPS is not needed: where the photos have it, it is the truth the errors are "
                   "measured against.")
@click.option("--interval", type=options.finite(MIN_INTERVAL_S, MAX_INTERVAL_S), default=None,
              help="With --photos: order by file name, this many seconds apart (for photos "
                   "without an EXIF time, which are refused otherwise).")
@click.option("--frames", "frames_csv", type=click.Path(dir_okay=False, path_type=Path),
              help="A CSV path,time_s[,heading_deg,altitude_m] of frames (e.g. from a video).")
@click.option("--start", callback=options.lonlat, default=None,
              help="LON,LAT of the first frame [default: no prior, anywhere on the grid].")
@opts.heading_options
@setting_options(TrackConfig)
@opts.register_options
@click.option("--register-sigma", type=options.finite(0.01, MAX_GROUND_M),
              default=REGISTERED_SIGMA_M, show_default=True,
              help="Sigma in metres of a registered fix in the filter (the registration errors "
                   "measured in benchmarks/results/register_*.md), or 1.5 pixels of the map "
                   "it was fitted on where that is more.")
@opts.calibration_option
@opts.setting_option
@opts.run_options
def track(model: Path | None, index_dir: Path | None, gallery_dir: Path | None,
          engine: str | None, out_dir: Path, sequence_ids: tuple[str, ...],
          photo_dir: Path | None, interval: float | None, frames_csv: Path | None,
          start: tuple[float, float] | None, headings: float | str | None, heading_sigma: float,
          flips: bool, turns: int, unrotated: bool, register: bool, matcher: str, k: int, against: str,
          register_sigma: float, calibration_file: Path | None, setting: int | None,
          image_size: int | None, batch_size: int, device: str, overwrite: bool, quiet: bool, **settings: Any) -> None:
    """Filter (online) and smooth (after the flight) the positions of a flight's frames.

    Each frame is retrieved against the tiles of --index or --gallery; an HMM over the map's
    locations (and unmapped ground, --unmapped-margin) combines the retrieval scores (softmax
    at --temperature) with the moves --max-speed allows (g2cl.position.hmm).

    With --register, each frame is also registered against its top --register-k tiles by
    local features (g2cl.position.register); a registered position enters the filter as a
    Gaussian fix of --register-sigma metres, unless the filter rejects it as impossible, and a
    frame whose most probable location agrees with its fix is placed at it (track.csv's
    `source`, `registered_failure`). With --gallery, registration needs --index too.
    A north-up model turns each frame by its heading (a photo's DJI XMP yaw, the CSV's
    heading_deg, or --heading); none is refused unless --unrotated (north-up already). A
    heading is a prior of --heading-sigma degrees (covering a reversed leg unless
    --no-heading-flips); with --register, the heading a registered frame measured is carried
    to the unregistered frames around it, which are then tried again.
    Each estimate's stage: registered, retrieval (--calibration calls it confident), filter
    (concentrated posterior), else none (the filter's prediction, marked as no fix).
    """
    from geotiles.outputs import check_destination

    _check_choices(index_dir, gallery_dir, model, photo_dir, frames_csv, sequence_ids,
                   interval, setting, register, headings)
    config = TrackConfig(**pop_settings(TrackConfig, settings))
    prior = opts.prior_settings(headings, heading_sigma, flips, turns)
    headings = None if prior.unknown else headings
    registration = opts.register_config(register, matcher, k, against)
    calibration = opts.read_calibration_option(calibration_file)
    sequences = _frames_from_files(photo_dir, frames_csv, interval, headings)  # before the model
    inputs = (index_dir, gallery_dir, model, photo_dir, frames_csv, calibration_file)
    check_destination(out_dir, [p for p in inputs if p], overwrite=overwrite, command="g2cl track")
    from ..deploy.track_files import write_track
    from ..position.sequences import index_sequences
    from ..position.track import check_headings, track_sequences

    def check(engine) -> None:  # the frames' headings, before the map's tiles are embedded
        if not prior.unknown:
            check_headings(sequences or (), north_up=engine.card.north_up, unrotated=unrotated)
        if calibration is not None:
            calibration.check_model(engine.card.checkpoint_sha256, calibration_file)

    engine, search_map = open_map(model, index_dir, gallery_dir, engine, device, setting, (),
                                  image_size, batch_size, quiet, register=opts.reads_tiles(registration),
                                  check=check)
    frames, metrics = track_sequences(
        engine, search_map, sequences or index_sequences(search_map.index, sequence_ids), config,
        start=start, register=registration, register_sigma_m=register_sigma,
        batch_size=batch_size, unrotated=unrotated, prior=prior,
        calibration=calibration or opts.gallery_calibration(search_map),
        progress=options.show_progress(quiet))
    write_track(out_dir, frames, metrics, search_map)
    if not quiet:
        _report(metrics, out_dir)


def _check_choices(index_dir, gallery_dir, model, photo_dir, frames_csv, sequence_ids, interval,
                   setting, register, headings) -> None:
    if index_dir is None and gallery_dir is None:
        raise click.UsageError("give --index, --gallery or both")
    if index_dir is None and photo_dir is None and frames_csv is None:
        raise click.UsageError("a gallery holds no flights: give --photos or --frames, or "
                               "--index for the index's simulated flights")
    if gallery_dir is not None and setting is not None:
        raise click.UsageError("a gallery's tiles were chosen when it was built: --setting "
                               "goes with --index alone")
    if photo_dir is not None and frames_csv is not None:
        raise click.UsageError("give --photos or --frames, not both")
    if sequence_ids and (photo_dir is not None or frames_csv is not None):
        raise click.UsageError("--sequence names simulated flights; it does not go with "
                               "--photos or --frames")
    if interval is not None and photo_dir is None:
        raise click.UsageError("--interval orders --photos by name; it needs --photos")
    if headings not in (None, opts.UNKNOWN_HEADING) and photo_dir is None and frames_csv is None:
        raise click.UsageError("--heading DEG goes with --photos or --frames: a simulated "
                               "flight's frames have their own (--heading unknown ignores them)")


def _frames_from_files(photo_dir, frames_csv, interval, heading):
    """The sequence of --photos or --frames (checked before the model loads), its frames
    turned by ``heading`` where given (as localise's --heading), else None."""
    from ..position.sequences import csv_sequence, photo_sequence

    if photo_dir is not None:
        sequence = photo_sequence(photo_dir, interval_s=interval)
    elif frames_csv is not None:
        sequence = csv_sequence(frames_csv)
    else:
        return None
    if heading is not None:
        sequence.heading_deg[:] = heading
    return [sequence]


def _report(metrics: dict, out_dir: Path) -> None:
    for sequence_id, by_estimate in metrics["sequences"].items():
        parts = [f"{name} median {m['median_m']:.1f} m, max {m['max_m']:.1f} m, "
                 f"{100 * m['within_10m']:.0f}% within 10 m" for name, m in by_estimate.items()]
        click.echo(f"{sequence_id}: " + "; ".join(parts))
    registered = ("" if metrics["registration"] is None else
                  f", {metrics['registration']['fixes_used']} registered fixes used")
    click.echo(f"{metrics['frames']} frames, {metrics['rejected']} raw fixes rejected{registered} "
               f"-> {out_dir}")
