"""Every setting of a G2CL training run, with its default, in one dataclass.

Defaults follow the paper where it states them (AdamW, learning rate 1e-4, batch size 128,
50 epochs, tau = 0.1, L_ALL = L_P + L_GS + L_GU + L_GC) and say why where it does not. A run's
config is resolved once (defaults, then a YAML file, then command-line overrides), checked,
and saved as RUN/config.yaml, so a run can be read back, resumed or rebuilt for evaluation.
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass
from pathlib import Path

import yaml

from geotiles import settings
from geotiles.errors import InputError
from geotiles.limits import MAX_ALTITUDE_M, MAX_GROUND_M, MAX_IMAGE_SIZE, MAX_SEED
from geotiles.outputs import write_text_atomic

from ..model.backbones import BACKBONES, DEFAULT_BACKBONE
from ..model.card import BATCH_NORM, PHOTOMETRIC
from .parts import GEOGRAPHIC_PARTS, PARTS

CONFIG_FILE = "config.yaml"
# Past these a value is a typo, not a run: a year of epochs, batches no GPU holds, threads by the
# thousand, an embedding wider than any backbone's features.
MAX_EPOCHS = 10_000
MAX_BATCH_PAIRS = 65_536
MAX_THREADS = 256
MAX_EMBED_DIM = 8192
# An index's `scale` is a scale number (geotiles cut) or a footprint in metres (DenseUAV's H80).
MAX_SCALE_VALUE = int(10 * MAX_GROUND_M)
APPEARANCE_SIDES = ("off", "satellite", "uav", "both")


@dataclass
class TrainConfig:
    """Every setting of a run. Constructing one checks it (:func:`geotiles.settings.check_settings`
    and the cross-field rules of :meth:`check`): an :class:`InputError` names the field."""

    # data
    index: str = settings.setting("", "Dataset directory (or its index.gpkg); resolved to an absolute "
                         "path.", option=False)
    setting: int | None = settings.setting(None, "DenseUAV Table 1 setting; empty keeps every satellite "
                                  "tile.", low=1, high=6)
    scales: tuple[int, ...] | None = settings.setting(None, "Satellite `scale` values of the index to "
                                             "keep; empty keeps all.", low=0,
                                             high=MAX_SCALE_VALUE)
    altitudes: tuple[float, ...] | None = settings.setting(None, "UAV altitudes to keep; empty keeps "
                                                  "all.", unit="m", low=0, low_open=True,
                                                  high=MAX_ALTITUDE_M)
    image_size: int | None = settings.setting(None, "Square side fed to the encoder; empty: the "
                                     "backbone's own.", unit="px", low=16, high=MAX_IMAGE_SIZE)
    # A compass works without GPS: views turned north-up by their recorded heading share the
    # orientation of the north-up satellite tiles.
    north_up: bool = settings.setting(True, "Turn UAV views north-up by their recorded heading; false "
                             "feeds them as they are.")
    cache_dir: str | None = settings.setting(None, "Decoded-image cache; empty: RUN/cache.")
    workers: int = settings.setting(2, "Threads that decode images into the cache (PIL releases the "
                           "GIL).", low=0, high=MAX_THREADS)

    # model
    backbone: str = settings.setting(DEFAULT_BACKBONE, "Encoder backbone (the paper uses convnext_tiny; "
                            "mobilenet_v2 trains on a CPU).", choices=tuple(BACKBONES))
    weights: str = settings.setting("imagenet", '"imagenet", "random", a weights file, a g2cl model '
                            'to fine-tune, or "base" (the shipped base model).')
    embed_dim: int | None = settings.setting(None, "Size of a projection after pooling; empty keeps the "
                                    "backbone's pooled feature size.", low=1, high=MAX_EMBED_DIM)
    # g2cl.model.encoder.standardise: "channel" standardises each image per channel, blind to
    # gains, offsets and haze.
    photometric: str = settings.setting("none", "What the encoder does to each image before its "
                               "backbone.", choices=PHOTOMETRIC)
    # A per-view model is told which view it embeds: galleries and tiles "satellite", photos
    # and frames "uav".
    batch_norm: str = settings.setting("shared", "The backbone's batch-norm statistics: shared by both "
                              "views, or per view (every weight still shared).",
                              choices=BATCH_NORM)

    # batches
    batch_size: int = settings.setting(128, "Pairs in a global batch (all ranks together).", low=1,
                                       high=MAX_BATCH_PAIRS)
    pairs_per_location: int = settings.setting(2, "V: same-location pairs per location in a batch, for "
                                      "L_GS/L_GU.", low=1, high=64)
    cluster_size: int = settings.setting(8, "Neighbouring locations drawn together, so phi has "
                                "neighbours to act on.", low=1, high=1024)

    # loss
    parts: tuple[str, ...] = settings.setting(("P", "GS", "GU", "GC"), "Parts of the loss.",
                                     choices=PARTS)
    tau: float = settings.setting(0.1, "Temperature of the contrastive loss, and of the model's "
                         "similarities after it.", low=1e-3, high=10)
    alpha: float = settings.setting(3.0, "Base weight of phi (the paper's value).", low=0, high=100)
    symmetric: bool = settings.setting(False, "Both directions of eq. (1) (the paper: one).")
    label_smoothing: float = settings.setting(0.0, "Label smoothing of the InfoNCE.", low=0, high=1,
                                     high_open=True)
    margin: float = settings.setting(0.3, "Margin of the triplet baselines.", low=0, high=10)

    # optimisation
    epochs: int = settings.setting(50, "Epochs in total.", low=1, high=MAX_EPOCHS)
    lr: float = settings.setting(1e-4, "Peak learning rate of AdamW.", low=0, low_open=True, high=1)
    weight_decay: float = settings.setting(0.05, "AdamW's weight decay (its usual choice for ConvNeXt; "
                                  "the paper gives none).", low=0, high=10)
    warmup_epochs: float = settings.setting(1.0, "Linear warm-up, then cosine decay to 0, both per step.",
                                   low=0, high=MAX_EPOCHS)
    grad_clip: float | None = settings.setting(100.0, "Gradient norm clip, a guard against spikes, not "
                                      "a regulariser; empty: none.", low=0, low_open=True,
                                      high=1e6)
    amp: bool = settings.setting(True, "Autocast where g2cl.model.backbones.autocast_dtype says it pays "
                        "off.")

    # augmentation (paper 3.1: "with a certain probability ... random flipping and color-jittering")
    augment_probability: float = settings.setting(0.5, "Chance that an image is augmented at all.",
                                         low=0, high=1)
    jitter: float = settings.setting(0.2, "Brightness, contrast and saturation factors drawn from "
                            "[1-j, 1+j].", low=0, high=1, high_open=True)
    # Each side's own small similarity: a real UAV's view is off its tile by the compass error
    # (a few degrees), the barometric altitude error (+-5 m at 80-100 m: +-6 % in scale) and a
    # position offset; mirrors and quarter turns are drawn per pair (g2cl.train.augment.augment).
    augment_shift: float = settings.setting(0.04, "Largest shift, a share of the image side per axis.",
                                   low=0, high=0.25)
    augment_turn_deg: float = settings.setting(5.0, "Largest turn of one side.", unit="deg", low=0,
                                      high=45)
    # A compass that lies: --heading unknown embeds a view at evenly spaced bearings, so the one
    # nearest the truth is off by up to 180/k deg (45 at k = 4). Views trained turned by that much
    # are what such retrieval needs (benchmarks/bench_headings.py measures it).
    heading_doubt_deg: float = settings.setting(0.0, "Turn every UAV view by a uniform draw in "
                                       "+-this before the rest (0: off).", unit="deg", low=0,
                                       high=180)
    # Fine-tuning a trained model: its stem and first stages kept (g2cl.train.freezing).
    frozen_stages: int = settings.setting(0, "Keep the network's stem and its first N stages as "
                                  "they start (0: train everything).", low=0, high=16)
    # Turned from the ground around the view (g2cl.train.ground), not with reflected borders.
    heading_doubt_ground: bool = settings.setting(True, "Make the heading-doubt turn from the "
                                         "ground around each view (false: reflect its borders).")
    augment_scale: float = settings.setting(0.06, "Largest scale change of one side, a share.", low=0,
                                   high=0.5)
    # Sensor-gap randomisation (geotiles.sensor_gap.SensorGapRanges at this strength: per-channel
    # gamma and gains, blur, resampling, haze, contrast, shadow, noise, JPEG, colour transfer).
    # The satellite side by default: the product is what differs from region to region, the
    # views come from one simulator.
    appearance: str = settings.setting("satellite", "Side whose images get the sensor-gap "
                              "randomisation.", choices=APPEARANCE_SIDES)
    appearance_strength: float = settings.setting(1.0, "Strength of the randomisation's ranges.", low=0,
                                         high=2)
    appearance_probability: float = settings.setting(0.5, "Chance per image.", low=0, high=1)
    # Band cross-talk, a hue turn, saturation: SensorGapRanges.colour_chance.
    appearance_colour: float = settings.setting(0.0, "Chance that a randomised image also gets another "
                                       "sensor's bands and colour processing.", low=0, high=1)
    # In smooth patches or where the ground has a colour: SensorGapRanges.mix_chance.
    appearance_mix: float = settings.setting(0.0, "Chance that a randomised image also gets a second gap "
                                    "over part of it.", low=0, high=1)

    # validation, run, device
    val_every: int = settings.setting(1, "Epochs between validations (when the index has 'val' "
                             "locations); 0: never.", low=0, high=MAX_EPOCHS)
    seed: int = settings.setting(0, "Random seed.", low=0, high=MAX_SEED)
    device: str = settings.setting("auto", "auto, cpu, cuda or cuda:N.")

    def __post_init__(self) -> None:
        self.check()

    def check(self, source: str | os.PathLike | None = None) -> None:
        """The ranges of the fields, then the rules between them; InputError naming ``source``."""
        settings.check_settings(self, source)
        if not self.parts:
            raise InputError(source, f"parts must be a non-empty selection of {', '.join(PARTS)}")
        check_world_size(self, 1, source)
        if self.device != "auto" and not (self.device == "cpu" or self.device.startswith("cuda")):
            raise InputError(source, f"device must be auto, cpu, cuda or cuda:N, not "
                                     f"{self.device!r}")


def check_world_size(config: TrainConfig, world_size: int,
                      source: str | os.PathLike | None = None) -> None:
    """Refuse a batch that ``world_size`` processes cannot split: every location must bring its
    V pairs to one process."""
    per_batch = config.pairs_per_location * world_size
    if config.batch_size % per_batch:
        raise InputError(source, f"batch_size {config.batch_size} must be a multiple of "
                                 f"pairs_per_location x processes = {per_batch}, so every "
                                 "location brings its V pairs to one process")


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


def config_from_dict(values: dict, base: TrainConfig | None = None,
                     source: str | os.PathLike | None = None) -> TrainConfig:
    """``base`` (default: the defaults) with ``values`` applied; unknown keys are errors."""
    known = _field_types()
    unknown = sorted(set(values) - set(known))
    if unknown:
        raise InputError(source, f"unknown setting(s) {', '.join(unknown)}; "
                                 f"known: {', '.join(known)}")
    coerced = {name: _coerce(name, value, source) for name, value in values.items()}
    try:
        return dataclasses.replace(base or TrainConfig(), **coerced)
    except InputError as exc:
        raise InputError(source, exc.problem) from None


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
    """Defaults, then the YAML file, then the overrides (None values are 'not given'); the
    result is checked as a whole, so an override may repair what the file alone would not
    allow."""
    values = {} if config_file is None else load_yaml(config_file)
    known = _field_types()
    for source, given in ((config_file, values), ("command line", overrides or {})):
        unknown = sorted(set(given) - set(known))
        if unknown:
            raise InputError(source, f"unknown setting(s) {', '.join(unknown)}; "
                                     f"known: {', '.join(known)}")
    coerced = {name: _coerce(name, value, config_file) for name, value in values.items()}
    coerced.update({name: _coerce(name, value, "command line")
                    for name, value in (overrides or {}).items() if value is not None})
    if coerced.get("index"):
        coerced["index"] = str(Path(coerced["index"]).resolve())
    try:
        return TrainConfig(**coerced)
    except InputError as exc:
        raise InputError(config_file or "command line", exc.problem) from None


def uses_neighbours(config: TrainConfig) -> bool:
    return any(part in GEOGRAPHIC_PARTS for part in config.parts)


def config_to_dict(config: TrainConfig) -> dict:
    """Plain YAML-safe values (tuples become lists)."""
    return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(config).items()}


def save_config(config: TrainConfig, path: str | os.PathLike) -> None:
    """Write the resolved config atomically."""
    write_text_atomic(path, yaml.safe_dump(config_to_dict(config), sort_keys=False))


def read_config(path: str | os.PathLike) -> TrainConfig:
    return config_from_dict(load_yaml(path), source=path)
