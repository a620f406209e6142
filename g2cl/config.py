"""Every setting of a G2CL training run, with its default, in one dataclass.

Defaults follow the paper where it states them (AdamW, learning rate 1e-4, batch size 128,
50 epochs, tau = 0.1, L_ALL = L_P + L_GS + L_GU + L_GC) and say why where it does not. A run's
config is resolved once (defaults, then a YAML file, then command-line overrides), checked,
and saved as RUN/config.yaml, so a run can be read back, resumed or rebuilt for evaluation.
"""

from __future__ import annotations

import dataclasses
import math
import os
from dataclasses import dataclass
from pathlib import Path

import yaml

from geotiles.errors import InputError
from geotiles.limits import MAX_IMAGE_SIZE
from geotiles.outputs import write_text_atomic

from .backbones import BACKBONES, DEFAULT_BACKBONE
from .losses import GEOGRAPHIC_PARTS, PARTS
from .model import BATCH_NORM, PHOTOMETRIC

CONFIG_FILE = "config.yaml"
APPEARANCE_SIDES = ("off", "satellite", "uav", "both")


@dataclass
class TrainConfig:
    # data
    index: str = ""  # dataset directory (or its index.gpkg); resolved to an absolute path
    setting: int | None = None  # DenseUAV Table 1 setting 1..6; None keeps every satellite tile
    scales: tuple[int, ...] | None = None  # satellite `scale` values of the index to keep; None = all
    altitudes: tuple[float, ...] | None = None  # UAV altitudes to keep (metres); None = all
    image_size: int | None = None  # square side fed to the encoder; None = the backbone's own
    # Turn UAV views north-up by their recorded heading (a compass works without GPS), so they
    # share the orientation of the north-up satellite tiles; False feeds them as they are.
    north_up: bool = True
    cache_dir: str | None = None  # decoded-image cache; None = RUN/cache
    workers: int = 2  # threads that decode images into the cache (PIL releases the GIL)

    # model
    backbone: str = DEFAULT_BACKBONE  # the paper uses convnext_tiny; this one trains on a CPU
    weights: str = "imagenet"  # "imagenet", "random" or a weights file
    embed_dim: int | None = None  # None keeps the backbone's pooled feature size
    # What the encoder does to each image before its backbone (g2cl.model.PHOTOMETRIC): "none", or
    # "channel", each image standardised per channel, blind to gains, offsets and haze.
    photometric: str = "none"
    # The backbone's batch-norm statistics (g2cl.model.BATCH_NORM): "shared" by both views, or
    # "per-view", each view normalised by its own (every weight still shared). A per-view model
    # is told which view it embeds: galleries and tiles "satellite", photos and frames "uav".
    batch_norm: str = "shared"

    # batches
    batch_size: int = 128  # pairs in a global batch (all ranks together)
    pairs_per_location: int = 2  # V: same-location pairs per location in a batch, for L_GS/L_GU
    cluster_size: int = 8  # neighbouring locations drawn together, so phi has neighbours to act on

    # loss
    parts: tuple[str, ...] = ("P", "GS", "GU", "GC")
    tau: float = 0.1
    alpha: float = 3.0  # the paper's value for phi's base weight
    symmetric: bool = False  # eq. (1) is one-directional
    label_smoothing: float = 0.0
    margin: float = 0.3  # only for the triplet baselines

    # optimisation
    epochs: int = 50
    lr: float = 1e-4
    weight_decay: float = 0.05  # AdamW's usual choice for ConvNeXt; the paper gives none
    warmup_epochs: float = 1.0  # linear warm-up, then cosine decay to 0, both per step
    grad_clip: float | None = 100.0  # a guard against spikes, not a regulariser
    amp: bool = True  # autocast where g2cl.backbones.autocast_dtype says it pays off

    # augmentation (paper 3.1: "with a certain probability ... random flipping and color-jittering")
    augment_probability: float = 0.5  # chance that an image is augmented at all
    jitter: float = 0.2  # brightness, contrast and saturation factors drawn from [1-j, 1+j]
    # Each side's own small similarity: a real UAV's view is off its tile by the compass error
    # (a few degrees), the barometric altitude error (+-5 m at 80-100 m: +-6 % in scale) and a
    # position offset; mirrors and quarter turns are drawn per pair (g2cl.data.augment).
    augment_shift: float = 0.04  # largest shift, a share of the image side per axis
    augment_turn_deg: float = 5.0
    augment_scale: float = 0.06
    # Sensor-gap randomisation (geotiles.appearance.SensorGapRanges at this strength: per-channel
    # gamma and gains, blur, resampling, haze, contrast, shadow, noise, JPEG, colour transfer) on
    # the images of one side: "satellite" | "uav" | "both" | "off". The satellite side by default:
    # the product is what differs from region to region, the views come from one simulator.
    appearance: str = "satellite"
    appearance_strength: float = 1.0
    appearance_probability: float = 0.5  # chance per image
    # Chance that a randomised image also gets another sensor's bands and colour processing
    # (band cross-talk, a hue turn, saturation: SensorGapRanges.colour_chance); 0: never.
    appearance_colour: float = 0.0
    # Chance that a randomised image also gets a second gap over part of it, in smooth patches
    # or where the ground has a colour (SensorGapRanges.mix_chance); 0: never.
    appearance_mix: float = 0.0

    # validation, run, device
    val_every: int = 1  # epochs between validations (when the index has 'val' locations); 0: never
    seed: int = 0
    device: str = "auto"  # auto | cpu | cuda | cuda:N


# Fields that change what a resumed run would compute; the rest may differ on --resume.
RESUMABLE_OVERRIDES = ("epochs", "device", "workers", "cache_dir", "val_every")


def _field_types() -> dict[str, str]:
    return {f.name: str(f.type) for f in dataclasses.fields(TrainConfig)}


def _coerce(name: str, value, source):
    """A YAML or command-line value turned into the field's type, or an InputError naming it."""
    kind = _field_types()[name]
    if isinstance(value, str) and value.lower() in ("none", "null") and "None" in kind:
        value = None
    if value is None:
        if "None" not in kind:
            raise InputError(source, f"{name} may not be empty")
        return None
    try:
        if kind.startswith("tuple"):
            items = value if isinstance(value, (list, tuple)) else str(value).split(",")
            item_type = str if "str" in kind else int if "int" in kind else float
            items = [item.strip() if isinstance(item, str) else item for item in items]
            return tuple(item_type(item) for item in items if item != "")
        if kind.startswith("bool"):
            if isinstance(value, bool):
                return value
            lowered = str(value).lower()
            if lowered not in ("true", "false", "1", "0", "yes", "no"):
                raise ValueError(value)
            return lowered in ("true", "1", "yes")
        if kind.startswith("int"):
            if isinstance(value, float) and not value.is_integer():
                raise ValueError(value)
            return int(value)
        if kind.startswith("float"):
            return float(value)
        return str(value)
    except (TypeError, ValueError):
        raise InputError(source, f"{name}: {value!r} is not a valid {kind}") from None


def config_from_dict(values: dict, base: TrainConfig | None = None, source=None) -> TrainConfig:
    """``base`` (default: the defaults) with ``values`` applied; unknown keys are errors."""
    known = _field_types()
    unknown = sorted(set(values) - set(known))
    if unknown:
        raise InputError(source, f"unknown setting(s) {', '.join(unknown)}; "
                                 f"known: {', '.join(known)}")
    coerced = {name: _coerce(name, value, source) for name, value in values.items()}
    return dataclasses.replace(base or TrainConfig(), **coerced)


def load_yaml(path: str | os.PathLike) -> dict:
    path = Path(path)
    try:
        content = yaml.safe_load(path.read_text())
    except FileNotFoundError:
        raise InputError(path, "config file not found") from None
    except yaml.YAMLError as exc:
        raise InputError(path, f"not valid YAML ({exc})") from None
    except UnicodeDecodeError:
        raise InputError(path, "not a text file (not UTF-8)") from None
    if content is None:
        return {}
    if not isinstance(content, dict):
        raise InputError(path, "must be a mapping of setting: value")
    return content


def resolve_config(
    config_file: str | os.PathLike | None = None, overrides: dict | None = None
) -> TrainConfig:
    """Defaults, then the YAML file, then the overrides (None values are 'not given'); checked."""
    config = TrainConfig()
    if config_file is not None:
        config = config_from_dict(load_yaml(config_file), config, source=config_file)
    given = {k: v for k, v in (overrides or {}).items() if v is not None}
    config = config_from_dict(given, config, source="command line")
    if config.index:
        config = dataclasses.replace(config, index=str(Path(config.index).resolve()))
    validate(config, source=config_file or "command line")
    return config


def validate(config: TrainConfig, world_size: int = 1, source=None) -> None:
    """Raise InputError for a setting that cannot work, naming it."""

    def fail(problem: str):
        raise InputError(source, problem)

    if config.backbone not in BACKBONES:
        fail(f"backbone {config.backbone!r} is not one of {', '.join(BACKBONES)}")
    if not config.parts or any(part not in PARTS for part in config.parts):
        fail(f"parts {config.parts} must be a non-empty selection of {', '.join(PARTS)}")
    if config.setting is not None and not 1 <= config.setting <= 6:
        fail(f"setting must be 1 to 6 or empty, not {config.setting}")
    if config.val_every < 0:
        fail(f"val_every must be 0 (never) or more, not {config.val_every}")
    for name in ("epochs", "batch_size", "pairs_per_location", "cluster_size"):
        if getattr(config, name) < 1:
            fail(f"{name} must be at least 1, not {getattr(config, name)}")
    if config.image_size is not None and not 16 <= config.image_size <= MAX_IMAGE_SIZE:
        fail(f"image_size must be 16 to {MAX_IMAGE_SIZE} pixels, not {config.image_size}")
    for item in dataclasses.fields(config):
        value = getattr(config, item.name)
        if isinstance(value, float) and not math.isfinite(value):
            fail(f"{item.name} must be a finite number, not {value}")
    if config.embed_dim is not None and config.embed_dim < 1:
        fail(f"embed_dim must be positive, not {config.embed_dim}")
    if config.workers < 0:
        fail(f"workers must be 0 or more, not {config.workers}")
    if config.tau <= 0 or config.lr <= 0:
        fail("tau and lr must be positive")
    if config.weight_decay < 0 or config.warmup_epochs < 0 or config.alpha < 0:
        fail("weight_decay, warmup_epochs and alpha may not be negative")
    if config.grad_clip is not None and config.grad_clip <= 0:
        fail(f"grad_clip must be positive or empty, not {config.grad_clip}")
    if not 0 <= config.label_smoothing < 1 or not 0 <= config.augment_probability <= 1:
        fail("label_smoothing must lie in [0, 1) and augment_probability in [0, 1]")
    if not 0 <= config.jitter < 1:
        fail(f"jitter must lie in [0, 1), not {config.jitter}")
    if not (0 <= config.augment_shift <= 0.25 and 0 <= config.augment_turn_deg <= 45
            and 0 <= config.augment_scale <= 0.5):
        fail("augment_shift must lie in [0, 0.25], augment_turn_deg in [0, 45] and "
             "augment_scale in [0, 0.5]")
    if config.photometric not in PHOTOMETRIC:
        fail(f"photometric must be one of {', '.join(PHOTOMETRIC)}, not {config.photometric!r}")
    if config.batch_norm not in BATCH_NORM:
        fail(f"batch_norm must be one of {', '.join(BATCH_NORM)}, not {config.batch_norm!r}")
    if config.appearance not in APPEARANCE_SIDES:
        fail(f"appearance must be one of {', '.join(APPEARANCE_SIDES)}, not {config.appearance!r}")
    if (not 0 <= config.appearance_strength <= 2 or not 0 <= config.appearance_probability <= 1
            or not 0 <= config.appearance_colour <= 1 or not 0 <= config.appearance_mix <= 1):
        fail("appearance_strength must lie in [0, 2], appearance_probability, "
             "appearance_colour and appearance_mix in [0, 1]")
    per_batch = config.pairs_per_location * world_size
    if config.batch_size % per_batch:
        fail(f"batch_size {config.batch_size} must be a multiple of pairs_per_location x "
             f"processes = {per_batch}, so every location brings its V pairs to one process")
    if config.device != "auto" and not (config.device == "cpu" or config.device.startswith("cuda")):
        fail(f"device must be auto, cpu, cuda or cuda:N, not {config.device!r}")


def uses_neighbours(config: TrainConfig) -> bool:
    return any(part in GEOGRAPHIC_PARTS for part in config.parts)


def config_to_dict(config: TrainConfig) -> dict:
    """Plain YAML-safe values (tuples become lists)."""
    return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(config).items()}


def save_config(config: TrainConfig, path: str | os.PathLike) -> None:
    """Write the resolved config atomically."""
    write_text_atomic(path, yaml.safe_dump(config_to_dict(config), sort_keys=False))


def read_config(path: str | os.PathLike) -> TrainConfig:
    config = config_from_dict(load_yaml(path), source=path)
    validate(config, source=path)
    return config

