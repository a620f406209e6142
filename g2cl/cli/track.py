"""`g2cl track`: position every frame of a flight with a Bayesian filter over the location grid."""

from __future__ import annotations

from pathlib import Path

import click

from geotiles.cli import options

from ..devices import resolve_device
from .evaluate import (
    batch_size_option,
    device_option,
    image_size_option,
    matcher_option,
    register_config,
    register_k_option,
    setting_option,
)
from .gallery import engine_option, model_option


@click.command(short_help="Position a whole flight: filtered and smoothed tracks.")
@model_option
@click.option("--index", "index_dir", type=click.Path(path_type=Path), default=None,
              help="Dataset directory: its satellite tiles are embedded at every call (unless "
                   "--gallery), its simulated flights tracked.")
@click.option("--gallery", "gallery_dir", type=click.Path(path_type=Path), default=None,
              help="A gallery from g2cl gallery build: only the frames are embedded. With "
                   "--index, the gallery's own index (its flights, its tiles' images).")
@engine_option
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
def track(checkpoint, index_dir, gallery_dir, engine, out_dir, sequence_ids, photo_dir, interval,
          frames_csv, start, max_speed, temperature, confidence_radius, register, register_k,
          matcher, register_sigma, setting, image_size, batch_size, device, overwrite, quiet):
    """Filter (online) and smooth (after the flight) the positions of a flight's frames.

    Each frame is retrieved against the satellite tiles of --index, or of --gallery (the map
    embedded once: only the frames are embedded, by --engine); an HMM over the map's
    locations combines the retrieval scores (softmax at --temperature) with a transition that
    allows what the elapsed time at --max-speed allows (see g2cl.track). Per frame: the raw
    top-1 fix, the filtered and smoothed positions, a confidence, and whether the raw fix was
    rejected as impossible.

    With --register, each frame is also registered against its top --register-k tiles by
    local features (g2cl.register); a registered position enters the filter as a Gaussian fix
    of --register-sigma metres, unless the filter rejects it as impossible, and a frame whose
    most probable location agrees with its fix is placed at the fix. Frames that do not
    register contribute retrieval only; track.csv's `source` says which did what.
    Registration reads the tiles' images, which a gallery does not hold: with --gallery it
    needs --index too.
    """
    import dataclasses

    from ..sequences import csv_sequence, index_sequences, photo_sequence
    from ..track import DEFAULT_MAX_SPEED_M_S, REGISTERED_SIGMA_M, TrackConfig, track_sequences
    from ..track_export import check_track_output, registration_summary, write_track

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
    registration = register_config(register, register_k, matcher)
    sigma = register_sigma or REGISTERED_SIGMA_M
    inputs = [p for p in (index_dir, gallery_dir, checkpoint, photo_dir, frames_csv)
              if p is not None]
    check_track_output(out_dir, overwrite, inputs)
    # Frames from files are checked before the model loads: a bad input fails at once.
    sequences = None
    if photo_dir is not None:
        sequences = [photo_sequence(photo_dir, interval_s=interval)]
    elif frames_csv is not None:
        sequences = [csv_sequence(frames_csv)]
    model, track_map = _load_map(checkpoint, index_dir, gallery_dir, engine, device, setting,
                                 image_size, registration, batch_size, quiet)
    if sequences is None:
        sequences = index_sequences(track_map.index, sequence_ids)
    config = TrackConfig(max_speed_m_s=max_speed or DEFAULT_MAX_SPEED_M_S,
                         temperature=temperature or model.tau,
                         confidence_radius_m=confidence_radius)
    frames, metrics = track_sequences(
        model, track_map, sequences, config, start=start, register=registration,
        register_sigma_m=sigma, batch_size=batch_size, progress=options.show_progress(quiet))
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
        "engine": model.kind,
        "index": None if index_dir is None else str(index_dir),
        "gallery": None if gallery_dir is None else str(gallery_dir),
    }
    write_track(out_dir, frames, content, track_map.tiles,
                None if track_map.index is None else track_map.index.root)
    if not quiet:
        for sequence_id, by_estimate in metrics.items():
            parts = [f"{name} median {m['median_m']:.1f} m, max {m['max_m']:.1f} m, "
                     f"{100 * m['within_10m']:.0f}% within 10 m" for name, m in by_estimate.items()]
            click.echo(f"{sequence_id}: " + "; ".join(parts))
        registered = ("" if registration is None else
                      f", {content['registration']['fixes_used']} registered fixes used")
        click.echo(f"{len(frames)} frames, {content['rejected']} raw fixes rejected{registered} "
                   f"-> {out_dir}")


def _load_map(checkpoint, index_dir, gallery_dir, engine, device, setting, image_size,
              registration, batch_size, quiet):
    """(engine, g2cl.track.TrackMap): the map embedded from --index, or read from --gallery."""
    from geotiles.errors import InputError
    from geotiles.index import read_index

    from ..engines import load_engine
    from ..gallery import read_gallery
    from ..queries import Selection
    from ..track import gallery_map, index_map

    index = None if index_dir is None else read_index(index_dir)  # the cheap checks first
    device = resolve_device(device)
    if gallery_dir is None:
        model = load_engine(checkpoint, engine, device=device, image_size=image_size)
        return model, index_map(model, index, selection=Selection.of(model.selection, setting=setting),
                                batch_size=batch_size, progress=options.show_progress(quiet))
    gallery = read_gallery(gallery_dir)
    if registration is not None and index is None:
        # The recorded path is named, not read: a gallery's files carry no promise about the
        # images now at the path it was built from, and every input is one the user names.
        raise InputError(gallery_dir, "holds no tile images, which --register matches frames "
                                      f"against: give --index {gallery.meta['index']} (the index "
                                      "it was built from) too")
    model = gallery.load_engine(checkpoint, engine, device=device, image_size=image_size)
    return model, gallery_map(gallery, model, index)
