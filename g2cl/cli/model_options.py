"""The options g2cl's model commands share (evaluate, localise, gallery, track, export), and the
checks they make before anything heavy is imported: a wrong path or value fails at once, not
after seconds of loading torch."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import click

from geotiles.cli import options
from geotiles.cli.settings import setting_options
from geotiles.limits import MAX_IMAGE_SIZE

from ..position.heading import DEFAULT_SIGMA_DEG, DEFAULT_TURNS, TURN_CHOICES, WIDE_SIGMA_DEG
from ..position.settings import RegisterConfig

if TYPE_CHECKING:
    from collections.abc import Callable

    from click.decorators import FC

    from ..deploy.engines import Engine
    from ..model.card import ModelCard, Selection
    from ..position.flight_headings import PriorSettings
    from ..search.calibration import Calibration
    from ..search.map import SearchMap

# Images per forward pass: past this a batch of 2048 px inputs would not fit any GPU.
MAX_BATCH_SIZE = 4096
# Locations listed (--top-k) or averaged (--refine-k) per query: a reading list, not the map.
MAX_LISTED = 100
BASE_DEFAULT = " [default: the shipped base model, trained on other regions]"
# --checkpoint of the commands that take --gallery too.
GALLERY_OR_BASE_DEFAULT = (" [default: with --gallery, the model that built it; else the shipped "
                           "base model, trained on other regions]")
MODEL_HELP = ("The model: a checkpoint, a training run folder (its last.pt), a pipeline run "
              "folder (its train/last.pt) or an exported .onnx (run by onnxruntime, no torch).")


def model_option(required: bool = True, extra: str = "") -> Callable[[FC], FC]:
    return click.option("--checkpoint", "model", required=required,
                        type=click.Path(path_type=Path), help=MODEL_HELP + extra)


engine_option = click.option(
    "--engine", type=click.Choice(["torch", "onnx"]), default=None,
    help="Run a checkpoint under onnxruntime (exported on the fly) [default: the model file "
         "says: onnxruntime for an .onnx, torch otherwise].",
)
device_option = click.option(
    "--device", default="auto", show_default=True,
    help="auto (a GPU when there is one), cpu, cuda or cuda:N.",
)
setting_option = click.option(
    "--setting", type=click.IntRange(1, 6), default=None,
    help="DenseUAV Table 1 setting that picks the gallery's satellite tiles "
         "[default: the model's training setting; every tile when it had none].",
)
gallery_split_option = click.option(
    "--gallery-split", "gallery_splits", multiple=True,
    help="Keep only gallery locations of this split (repeatable) [default: every location].",
)
image_size_option = click.option(
    "--image-size", type=click.IntRange(16, MAX_IMAGE_SIZE), default=None,
    help=f"Square side fed to the encoder, 16 to {MAX_IMAGE_SIZE} [default: the model's].",
)
batch_size_option = click.option(
    "--batch-size", type=click.IntRange(1, MAX_BATCH_SIZE), default=64, show_default=True,
    help="Images per forward pass.",
)
# How a north-up model turns images without a heading (g2cl.position.photos.query_headings):
# localise and track alike.
def prior_settings(headings: float | str | None, sigma: float, flips: bool,
                   turns: int) -> PriorSettings:
    """The heading prior settings of --heading, --heading-sigma, --heading-flips, --turns."""
    from ..position.flight_headings import PriorSettings

    return PriorSettings(sigma_deg=sigma, flips=flips, turns=turns,
                         unknown=headings == UNKNOWN_HEADING)


class HeadingValue(options.FiniteFloat):
    """--heading: a finite bearing in degrees, or 'unknown' (no prior at all)."""

    name = "deg|unknown"

    def convert(self, value: Any, param: click.Parameter | None,
                ctx: click.Context | None) -> float | str:
        if isinstance(value, str) and value.strip().lower() == UNKNOWN_HEADING:
            return UNKNOWN_HEADING
        return super().convert(value, param, ctx)


UNKNOWN_HEADING = "unknown"
heading_option = click.option(
    "--heading", "headings", type=HeadingValue(-360, 360), default=None, metavar="DEG|unknown",
    help="Compass bearing (deg) of the images' top edge; overrides each image's own (a "
         "photo's DJI XMP yaw, a frames CSV's heading_deg). 'unknown': no heading prior at all; "
         "each image is embedded at --turns bearings and registration accepts any rotation.",
)
heading_sigma_option = click.option(
    "--heading-sigma", type=options.finite(0, 180), default=DEFAULT_SIGMA_DEG, show_default=True,
    metavar="DEG", help="Standard deviation of every heading prior (metadata or --heading): "
                        f"registration accepts rotations within 3 sigma; past {WIDE_SIGMA_DEG:g} "
                        "the heading counts as unknown.",
)
heading_flips_option = click.option(
    "--heading-flips/--no-heading-flips", "flips", default=True, show_default=True,
    help="The prior covers a heading 180 deg off (a leg whose compass or yaw tag is reversed): "
         "images are also embedded turned by 180 deg, and registration accepts such a fit.",
)
turns_option = click.option(
    "--turns", type=click.Choice([str(t) for t in TURN_CHOICES]), default=str(DEFAULT_TURNS),
    show_default=True, callback=lambda ctx, param, value: int(value),
    help="Bearings each image without a usable heading prior is embedded at (evenly spaced).",
)
unrotated_option = click.option(
    "--unrotated", is_flag=True,
    help="Images without a heading are north-up already: use them as they are.",
)
refine_k_option = click.option(
    "--refine-k", type=click.IntRange(1, MAX_LISTED), default=5, show_default=True,
    help="The estimate is the similarity-weighted mean of this many best tile centres.",
)

calibration_option = click.option(
    "--calibration", "calibration_file", type=click.Path(dir_okay=False, path_type=Path),
    default=None, metavar="JSON",
    help="The model's calibration (calibration.json of a g2cl evaluate of it): a retrieval "
         "it calls confident is a fix; without it (and none in --gallery) only registered "
         "images get one, the others stage none.")


def read_calibration_option(path: Path | None) -> Calibration | None:
    """The calibration --calibration names (None without one), read before any model."""
    if path is None:
        return None
    from ..search.calibration import read_calibration

    return read_calibration(path)


def calibration_check(calibration: Calibration | None,
                      path: Path | None) -> Callable[[Engine], None] | None:
    """For :func:`g2cl.cli.maps.open_map`'s ``check``: refuse a calibration fitted for another
    model than the engine's (None without a calibration)."""
    if calibration is None:
        return None
    return lambda engine: calibration.check_model(engine.card.checkpoint_sha256, path)


def gallery_calibration(search_map: SearchMap) -> Calibration | None:
    """The calibration a map's gallery holds (None: no gallery, or none in it)."""
    return None if search_map.gallery is None else search_map.gallery.calibration


def index_option(required: bool = True,
                 help: str = "Dataset directory (or its index.gpkg).") -> Callable[[FC], FC]:
    return click.option("--index", "index_dir", required=required,
                        type=click.Path(path_type=Path), help=help)


def register_options(command: FC) -> FC:
    """--register and the registration settings (:class:`RegisterConfig`'s matcher, k and
    target)."""
    command = setting_options(RegisterConfig, ["matcher", "k", "against"])(command)
    return click.option(
        "--register", is_flag=True,
        help="Also register each view against its top --register-k tiles by local features "
             "and re-rank them by verified inliers (g2cl.position.register).")(command)


def register_config(register: bool, matcher: str, k: int,
                    against: str = "tiles") -> RegisterConfig | None:
    """The registration settings, or None without --register."""
    return RegisterConfig(matcher=matcher, k=k, against=against) if register else None


def reads_tiles(registration: RegisterConfig | None) -> bool:
    """Whether registration reads the gallery tiles' images (which a gallery alone lacks)."""
    return registration is not None and registration.against == "tiles"


def model_path(model: Path | None) -> Path | None:
    """The model file a --checkpoint names (:func:`g2cl.model.checkpoint.model_file`),
    resolved before anything heavy is imported."""
    from ..model.checkpoint import model_file

    return None if model is None else model_file(model)


def open_engine(model: Path, engine: str | None, device: str,
                image_size: int | None = None) -> Engine:
    """The engine of ``model`` (:func:`g2cl.deploy.engines.load_engine`) on ``device``."""
    from ..deploy.engines import load_engine

    if engine == "onnx" or (engine is None and model.suffix.lower() == ".onnx"):
        return load_engine(model, engine, image_size=image_size)
    from ..model.devices import resolve_device

    return load_engine(model, engine, device=resolve_device(device), image_size=image_size)


def selection_of(card: ModelCard, setting: int | None) -> Selection:
    """The model's selection with --setting where given."""
    from ..model.card import Selection

    return Selection.of(card, setting=setting)


def _stacked(*decorators):
    def decorate(command):
        for decorator in reversed(decorators):
            command = decorator(command)
        return command

    return decorate


# How a model command runs (--engine, --image-size, --batch-size, --device) and what it may
# replace and print (--overwrite, --quiet).
run_options = _stacked(engine_option, image_size_option, batch_size_option, device_option,
                       options.overwrite, options.quiet)
# --heading DEG|unknown, its prior's spread and hypotheses, and --unrotated.
heading_options = _stacked(heading_option, heading_sigma_option, heading_flips_option,
                           turns_option, unrotated_option)
# The model and the dataset: --checkpoint, --index.
model_index_options = _stacked(model_option(), index_option())
# The gallery's tiles of an index: --setting, --gallery-split.
tiles_options = _stacked(setting_option, gallery_split_option)
