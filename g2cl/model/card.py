"""A model's card: what it was trained on and how it must be run.

The card travels with every model: inside a training checkpoint, in an ONNX export's metadata and
in a gallery's ``gallery.json``. Whoever runs the model reads the settings inference needs from
it (the image size, the temperature of its similarities, whether views are turned north-up, how
batch-norm statistics are kept, what each image is standardised by, the tiles it was trained and
validated on) instead of passing them by hand, and the checkpoint's sha256 ties a gallery to the
weights that embedded it. Plain Python: reading a card needs neither torch nor onnxruntime.
"""

from __future__ import annotations

import dataclasses
import math
import os
from dataclasses import dataclass
from typing import Any, Protocol

from geotiles.errors import InputError
from geotiles.limits import MAX_IMAGE_SIZE

# The two sides of a pair. A model with per-view batch norm (BATCH_NORM) is told which one it
# embeds; one with shared statistics embeds both alike.
VIEWS = ("satellite", "uav")
# Where the backbone's batch-norm statistics come from (g2cl.model.encoder): "shared" by both
# views, or "per-view", each view normalised by its own (every weight still shared).
BATCH_NORM = ("shared", "per-view")
# What the encoder does to each image before its backbone (g2cl.model.encoder.standardise):
# "none", or "channel", each image standardised per channel over its own pixels.
PHOTOMETRIC = ("none", "channel")
# The key under which checkpoints, ONNX metadata and galleries store the card.
CARD_KEY = "model_card"
# Past this a card's embedding width is damage, not a network (the widest backbone gives 1280).
MAX_EMBED_DIM = 65_536


@dataclass(frozen=True)
class Selection:
    """Which tiles of an index take part; None keeps everything of that kind."""

    setting: int | None = None  # DenseUAV Table 1: satellite images per location
    scales: tuple[int, ...] | None = None  # satellite `scale` values
    altitudes: tuple[float, ...] | None = None  # UAV altitudes in metres

    @classmethod
    def of(cls, config: object,
           **changes: int | tuple[int, ...] | tuple[float, ...] | None) -> Selection:
        """The selection of a training config (or a card's), with ``changes`` (a command's
        ``setting``) where they are not None."""
        source = getattr(config, "selection", config)
        chosen = {name: getattr(source, name, None) for name in ("setting", "scales", "altitudes")}
        chosen.update({name: value for name, value in changes.items() if value is not None})
        return cls(**chosen)

    def to_dict(self) -> dict:
        return {"setting": self.setting,
                "scales": None if self.scales is None else list(self.scales),
                "altitudes": None if self.altitudes is None else list(self.altitudes)}

    @classmethod
    def from_dict(cls, values: object, source: str | os.PathLike | None = None) -> Selection:
        if values is None:
            return cls()
        if not isinstance(values, dict):
            raise InputError(source, f"model card: selection must be a mapping, not {_shown(values)}")
        setting = values.get("setting")
        if setting is not None and (not isinstance(setting, int) or not 1 <= setting <= 6):
            raise InputError(source, f"model card: selection setting must be 1 to 6 or empty, "
                                     f"not {_shown(setting)}")
        return cls(setting, _numbers(values.get("scales"), int, "scales", source),
                   _numbers(values.get("altitudes"), float, "altitudes", source))


def _shown(value: object) -> str:
    """A value of a card in a message, cut short (a damaged file may hold anything)."""
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


def _numbers(values, kind, name: str, source):
    if values is None:
        return None
    if not isinstance(values, (list, tuple)) or not all(
            isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
            for v in values):
        raise InputError(source, f"model card: selection {name} must be a list of numbers, "
                                 f"not {_shown(values)}")
    return tuple(kind(v) for v in values)


class CardSettings(Protocol):
    """What :meth:`ModelCard.from_settings` reads of a training run's settings (a
    :class:`g2cl.train.config.TrainConfig`, or the settings a checkpoint's config rebuilds):
    these, and ``batch_norm``, ``photometric`` and the selection's fields where it has them."""

    backbone: str
    tau: float
    north_up: bool


@dataclass(frozen=True)
class ModelCard:
    """The settings a trained encoder is run with, and which weights they belong to.

    ``embed_dim`` and ``image_size`` are the network's output size and the square side it was
    trained at (resolved: never None); ``tau`` the training temperature of its contrastive loss,
    which is also the scale at which its similarities are turned into probabilities
    (:attr:`temperature`); ``selection`` the tiles and views it was trained and validated on,
    the gallery it is meant to search; ``checkpoint_sha256`` the sha256 of the checkpoint file
    the weights come from (None inside the checkpoint itself, which cannot hold its own hash).
    """

    backbone: str
    embed_dim: int
    image_size: int
    tau: float
    north_up: bool = True
    batch_norm: str = "shared"
    photometric: str = "none"
    selection: Selection = Selection()
    checkpoint_sha256: str | None = None

    def __post_init__(self) -> None:
        self.check()

    @property
    def temperature(self) -> float:
        """The softmax temperature of the model's similarities: its training tau."""
        return self.tau

    @property
    def per_view(self) -> bool:
        """Whether tiles and photos are embedded with their own batch-norm statistics."""
        return self.batch_norm == "per-view"

    def check(self, source: str | os.PathLike | None = None) -> None:
        """Refuse a card no model could have: one :class:`InputError` naming the field."""
        problems = []
        if not isinstance(self.backbone, str) or not 0 < len(self.backbone) <= 100:
            problems.append(f"backbone must be a name, not {_shown(self.backbone)}")
        for name, most in (("embed_dim", MAX_EMBED_DIM), ("image_size", MAX_IMAGE_SIZE)):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or not 1 <= value <= most:
                problems.append(f"{name} must be a positive whole number up to {most}, not "
                                f"{_shown(value)}")
        if not isinstance(self.tau, (int, float)) or isinstance(self.tau, bool) or not math.isfinite(
                self.tau) or self.tau <= 0:
            problems.append(f"tau must be a positive number, not {_shown(self.tau)}")
        if not isinstance(self.north_up, bool):
            problems.append(f"north_up must be true or false, not {_shown(self.north_up)}")
        if self.batch_norm not in BATCH_NORM:
            problems.append(f"batch_norm must be one of {', '.join(BATCH_NORM)}, "
                            f"not {_shown(self.batch_norm)}")
        if self.photometric not in PHOTOMETRIC:
            problems.append(f"photometric must be one of {', '.join(PHOTOMETRIC)}, "
                            f"not {_shown(self.photometric)}")
        if self.checkpoint_sha256 is not None and not (
                isinstance(self.checkpoint_sha256, str) and len(self.checkpoint_sha256) == 64
                and set(self.checkpoint_sha256) <= set("0123456789abcdef")):
            problems.append(f"checkpoint_sha256 must be 64 hex digits, not "
                            f"{_shown(self.checkpoint_sha256)}")
        if problems:
            raise InputError(source, f"model card: {problems[0]}")

    def replace(self, **changes: Any) -> ModelCard:
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        """Plain JSON values."""
        values = dataclasses.asdict(self)
        values["selection"] = self.selection.to_dict()
        return values

    @classmethod
    def from_dict(cls, values: object, source: str | os.PathLike | None = None) -> ModelCard:
        """A card read back from JSON (a checkpoint, an export, a gallery), checked; every fault
        is one :class:`InputError` naming ``source``."""
        if not isinstance(values, dict):
            raise InputError(source, f"model card must be a mapping, not {type(values).__name__}")
        names = {field.name for field in dataclasses.fields(cls)}
        missing = [name for name in ("backbone", "embed_dim", "image_size", "tau")
                   if name not in values]
        if missing:
            raise InputError(source, f"model card lacks {', '.join(missing)}")
        known = {name: values[name] for name in names if name in values}
        known["selection"] = Selection.from_dict(values.get("selection"), source)
        try:
            return cls(**known)
        except InputError as exc:
            raise InputError(source, exc.problem) from None

    @classmethod
    def from_settings(cls, settings: CardSettings, *, embed_dim: int, image_size: int,
                      checkpoint_sha256: str | None = None) -> ModelCard:
        """The card of a model trained with ``settings`` (a :class:`g2cl.train.config.TrainConfig`
        or anything with its fields), whose network came out ``embed_dim`` wide and was fed
        ``image_size`` px images."""
        return cls(backbone=settings.backbone, embed_dim=int(embed_dim), image_size=int(image_size),
                   tau=float(settings.tau), north_up=bool(settings.north_up),
                   batch_norm=getattr(settings, "batch_norm", "shared"),
                   photometric=getattr(settings, "photometric", "none"),
                   selection=Selection.of(settings), checkpoint_sha256=checkpoint_sha256)
