"""`g2cl track`: position every frame of a flight with a Bayesian filter over the location grid."""

from __future__ import annotations

from pathlib import Path

import click

from geotiles.cli import options

from .evaluate import (
    batch_size_option,
    checkpoint_option,
    device_option,
    image_size_option,
    index_option,
    load_model,
    matcher_option,
    register_config,
    register_k_option,
    setting_option,
)


@click.command(short_help="Position a whole flight: filtered and smoothed tracks.")
@checkpoint_option
@index_option
@click.option("--out", "out_dir", required=True, type=click.Path(file_okay=False, path_type=Path),
              help="Folder for track.csv, track.gpkg, track.gpx, track.png and metrics.json.")
@click.option("--sequence", "sequence_ids", multiple=True,
              help="A simulated flight of --index (repeatable) [default: every flight there].")
@click.option("--photos", "photo_dir", type=click.Path(file_okay=False, path_type=Path),
              help="A folder of drone photos, ordered by EXIF time, instead of simulated flights.")
@click.option("--interval", type=options.finite(min=0, min_open=True), default=None,
              help="With --photos: order by file name, this many seconds apart (for photos "
                   "without an EXIF time, which are refused otherwise).")
@click.option("--frames", "frames_csv", type=click.Path(dir_okay=False, path_type=Path),
              help="A CSV path,time_s[,heading_deg,altitude_m] of frames (e.g. from a video).")
@click.option("--start", callback=options.lonlat, default=None,
              help="LON,LAT of the first frame [default: no prior, anywhere on the grid].")
@click.option("--max-speed", type=options.finite(min=0, min_open=True), default=None,
              help="Fastest ground speed in m/s the transition allows [default: 15, a "
                   "multirotor survey's cruise].")
@click.option("--temperature", type=options.finite(min=0, min_open=True), default=None,
              help="Softmax temperature of the retrieval emission [default: the training tau].")
@click.option("--confidence-radius", type=options.finite(min=0), default=10.0,
              show_default=True, help="Confidence = posterior mass within this many metres.")
@click.option("--register", is_flag=True,
              help="Also register each frame against its top --register-k tiles by local "
                   "features (g2cl.register) and feed the registered positions to the filter.")
@register_k_option
@matcher_option
@click.option("--register-sigma", type=options.finite(min=0, min_open=True), default=None,
              help="Sigma in metres of a registered fix in the filter [default: 2, the "
                   "registration errors measured in benchmarks/results/register_*.md].")
@setting_option
@image_size_option
@batch_size_option
@device_option
@options.overwrite
@options.quiet
def track(checkpoint, index_dir, out_dir, sequence_ids, photo_dir, interval, frames_csv, start,
          max_speed, temperature, confidence_radius, register, register_k, matcher,
          register_sigma, setting, image_size, batch_size, device, overwrite, quiet):
    """Filter (online) and smooth (after the flight) the positions of a flight's frames.

    Each frame is retrieved against the satellite tiles of --index; an HMM over the index's
    locations combines the retrieval scores (softmax at --temperature) with a transition that
    allows what the elapsed time at --max-speed allows (see g2cl.track). Per frame: the raw
    top-1 fix, the filtered and smoothed positions, a confidence, and whether the raw fix was
    rejected as impossible.

    With --register, each frame is also registered against its top --register-k tiles by
    local features (g2cl.register); a registered position enters the filter as a Gaussian fix
    of --register-sigma metres, unless the filter rejects it as impossible, and a frame whose
    most probable location agrees with its fix is placed at the fix. Frames that do not
    register contribute retrieval only; track.csv's `source` says which did what.
    """
    import dataclasses

    from ..evaluate import gallery_tiles
    from ..sequences import csv_sequence, index_sequences, photo_sequence
    from ..track import DEFAULT_MAX_SPEED_M_S, REGISTERED_SIGMA_M, TrackConfig, track_sequences
    from ..track_export import check_track_output, registration_summary, write_track

    if photo_dir is not None and frames_csv is not None:
        raise click.UsageError("give --photos or --frames, not both")
    if sequence_ids and (photo_dir is not None or frames_csv is not None):
        raise click.UsageError("--sequence names simulated flights; it does not go with "
                               "--photos or --frames")
    if interval is not None and photo_dir is None:
        raise click.UsageError("--interval orders --photos by name; it needs --photos")
    registration = register_config(register, register_k, matcher)
    sigma = register_sigma or REGISTERED_SIGMA_M
    inputs = [p for p in (index_dir, checkpoint, photo_dir, frames_csv) if p is not None]
    check_track_output(out_dir, overwrite, inputs)
    # Frames from files are checked before the model loads: a bad input fails at once.
    sequences = None
    if photo_dir is not None:
        sequences = [photo_sequence(photo_dir, interval_s=interval)]
    elif frames_csv is not None:
        sequences = [csv_sequence(frames_csv)]
    encoder, train_config, index, device, setting, image_size = load_model(
        checkpoint, index_dir, device, setting, image_size)
    if sequences is None:
        sequences = index_sequences(index, sequence_ids)
    config = TrackConfig(max_speed_m_s=max_speed or DEFAULT_MAX_SPEED_M_S,
                         temperature=temperature or train_config.tau,
                         confidence_radius_m=confidence_radius)
    frames, metrics = track_sequences(
        encoder, index, sequences, config, image_size=image_size, north_up=train_config.north_up,
        start=start, setting=setting, register=registration, register_sigma_m=sigma,
        batch_size=batch_size, device=device, progress=options.show_progress(quiet))
    content = {
        "sequences": metrics,
        "frames": len(frames),
        "rejected": int(frames["rejected"].sum()),
        "settings": dataclasses.asdict(config),
        "start": start,
        "stage": ("retrieval (registration not used)" if registration is None else
                  "retrieval + registered fixes"),
        "registration": None if registration is None else registration_summary(
            frames, registration, sigma),
        "checkpoint": str(checkpoint),
        "index": str(index_dir),
    }
    write_track(out_dir, frames, content, gallery_tiles(index, setting=setting), index.root)
    if not quiet:
        for sequence_id, by_estimate in metrics.items():
            parts = [f"{name} median {m['median_m']:.1f} m, max {m['max_m']:.1f} m, "
                     f"{100 * m['within_10m']:.0f}% within 10 m" for name, m in by_estimate.items()]
            click.echo(f"{sequence_id}: " + "; ".join(parts))
        registered = ("" if registration is None else
                      f", {content['registration']['fixes_used']} registered fixes used")
        click.echo(f"{len(frames)} frames, {content['rejected']} raw fixes rejected{registered} "
                   f"-> {out_dir}")
