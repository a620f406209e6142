"""A trained model on disk: where a model argument points, the checkpoint read safely, and the
encoder and card it holds.

A checkpoint is one ``torch.save`` file holding plain state dicts, the resolved training config
as a dict, the model's card (:mod:`g2cl.model.card`; checkpoints older than the card have it
rebuilt from their config), the epoch it completed, the RNG states and the epoch's metrics
(:mod:`g2cl.train.checkpoints` writes it). It is read with ``weights_only=True``, so loading a
checkpoint never runs code from the file. The encoder is rebuilt from the saved settings with
``weights="random"`` and then loaded strictly, so no ImageNet file is needed to use a trained
model.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path
from types import SimpleNamespace
from typing import TYPE_CHECKING

from geotiles.errors import InputError

from .backbones import BACKBONES
from .card import BATCH_NORM, CARD_KEY, PHOTOMETRIC, ModelCard
from .torch_files import torch_load

if TYPE_CHECKING:  # torch loads with a checkpoint, never with a card or an ONNX model
    import torch
    from torch import nn

    from .encoder import Encoder

CHECKPOINT_FORMAT = 1
REQUIRED_KEYS = ("format", "model", "optimizer", "scheduler", "epoch", "config", "rng_state")
# The model of a training run: its last checkpoint, the end of the planned schedule (best.pt,
# picked on the 'val' views, must be named). A pipeline run keeps its training in TRAIN_FOLDER.
MODEL_FILE = "last.pt"
TRAIN_FOLDER = "train"
ONNX_SUFFIX = ".onnx"
# A base model (g2cl.model.base) is a checkpoint with this entry, whose format this version reads.
BASE_KEY = "base"
BASE_FORMAT = 1


def file_sha256(path: str | os.PathLike) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def model_file(path: str | os.PathLike) -> Path:
    """The file a model argument names: a checkpoint or an ``.onnx`` export as given; a training
    run folder, its ``last.pt``; a pipeline run folder (``pipelines/train_region.py``), its
    ``train/last.pt``. An :class:`InputError` says what was looked for where nothing fits."""
    path = Path(path)
    if path.is_dir():
        for candidate in (path / MODEL_FILE, path / TRAIN_FOLDER / MODEL_FILE):
            if candidate.is_file():
                return candidate
        raise InputError(path, f"holds no model: no {MODEL_FILE} (a training run) or "
                               f"{TRAIN_FOLDER}/{MODEL_FILE} (a pipeline run)")
    if not path.is_file():
        what = "ONNX model" if path.suffix.lower() == ONNX_SUFFIX else "checkpoint"
        raise InputError(path, f"{what} not found")
    return path


def is_onnx(path: str | os.PathLike) -> bool:
    return Path(path).suffix.lower() == ONNX_SUFFIX


def read_checkpoint(path: str | os.PathLike, device: str | torch.device = "cpu") -> dict:
    """The raw content of a checkpoint file (``path``: as :func:`model_file` resolves it),
    checked for the keys and the format this version reads; ``content["path"]`` is the file."""
    path = model_file(path)
    if is_onnx(path):
        raise InputError(path, "is an ONNX export, not a training checkpoint")
    return checked_checkpoint(torch_load(path, "g2cl checkpoint", map_location=device), path)


def checked_checkpoint(content: object, path: Path) -> dict:
    """``content``, loaded from the file ``path``, checked as :func:`read_checkpoint` checks a
    checkpoint; ``content["path"]`` is the file."""
    if not isinstance(content, dict) or any(key not in content for key in REQUIRED_KEYS):
        raise InputError(path, "not a g2cl training checkpoint (keys missing)")
    if content["format"] != CHECKPOINT_FORMAT:
        raise InputError(path, f"checkpoint format {content['format']}, this version reads "
                               f"{CHECKPOINT_FORMAT}")
    if not isinstance(content["config"], dict):
        raise InputError(path, "not a g2cl training checkpoint (its config is not a mapping)")
    check_base_entry(content, path)
    epoch = content["epoch"]
    if not isinstance(epoch, int) or isinstance(epoch, bool) or epoch < 0:
        raise InputError(path, f"checkpoint epoch must be a whole number of at least 0, not "
                               f"{type(epoch).__name__}")
    for key in ("model", "optimizer", "scheduler", "rng_state", "metrics", CARD_KEY):
        if key in content and not isinstance(content[key], dict):
            raise InputError(path, f"not a g2cl training checkpoint (its {key} is not a mapping)")
    content["path"] = path
    return content


def check_base_entry(content: dict, path: str | os.PathLike) -> None:
    """Refuse a base model file of another format than this version reads."""
    entry = content.get(BASE_KEY)
    if entry is None:
        return
    if not isinstance(entry, dict) or entry.get("format") != BASE_FORMAT:
        found = entry.get("format") if isinstance(entry, dict) else entry
        raise InputError(path, f"is a base model of format {found!r}; this version of g2cl reads "
                               f"format {BASE_FORMAT}: use the base model it ships, or rebuild it "
                               "with python -m benchmarks.train_base")


def architecture(config: dict, source: str | os.PathLike | None) -> SimpleNamespace:
    """The settings that rebuild a checkpoint's network (backbone, projection size, photometric
    and batch-norm modes) and its card's (tau, north-up, image size, the selection), checked.
    Checkpoints older than the photometric setting fed their backbone the images as they were."""
    settings = SimpleNamespace(
        backbone=config.get("backbone"), embed_dim=config.get("embed_dim"),
        photometric=config.get("photometric", "none"), batch_norm=config.get("batch_norm", "shared"),
        tau=config.get("tau", 0.1), north_up=config.get("north_up", True),
        image_size=config.get("image_size"), setting=config.get("setting"),
        scales=_tuple(config.get("scales")), altitudes=_tuple(config.get("altitudes")))
    if settings.backbone not in BACKBONES:
        raise InputError(source, f"backbone {settings.backbone!r} is not one of "
                                 f"{', '.join(BACKBONES)}")
    if settings.photometric not in PHOTOMETRIC or settings.batch_norm not in BATCH_NORM:
        raise InputError(source, f"photometric {settings.photometric!r} or batch_norm "
                                 f"{settings.batch_norm!r} is not one this version knows")
    if settings.embed_dim is not None and (not isinstance(settings.embed_dim, int)
                                           or settings.embed_dim < 1):
        raise InputError(source, f"embed_dim must be positive, not {settings.embed_dim!r}")
    return settings


def _tuple(values):
    return None if values is None else tuple(values)


def checkpoint_card(content: dict, embed_dim: int, input_size: int,
                    sha256: str | None = None) -> ModelCard:
    """The card of a checkpoint's model: the one it carries, else (older checkpoints) the one
    its config implies for a network ``embed_dim`` wide whose backbone's own size is
    ``input_size``; ``sha256`` is the file's."""
    source = content.get("path")
    if CARD_KEY in content:
        return ModelCard.from_dict(content[CARD_KEY], source).replace(checkpoint_sha256=sha256)
    settings = architecture(content["config"], source)
    return ModelCard.from_settings(settings, embed_dim=embed_dim,
                                   image_size=settings.image_size or input_size,
                                   checkpoint_sha256=sha256)


def load_model(path: str | os.PathLike,
               device: str | torch.device = "cpu") -> tuple[Encoder, ModelCard]:
    """(encoder, card) of the checkpoint that ``path`` names (:func:`model_file`): the trained
    encoder in eval mode on ``device``, and its :class:`~g2cl.model.card.ModelCard` with the
    file's sha256."""
    from .encoder import build_encoder

    content = read_checkpoint(path, device="cpu")
    source = content["path"]
    settings = architecture(content["config"], source)
    encoder = build_encoder(settings.backbone, "random", settings.embed_dim, settings.photometric,
                            settings.batch_norm)
    check_weights_fit(encoder, content["model"], source, settings.backbone)
    encoder.load_state_dict(content["model"])
    card = checkpoint_card(content, encoder.embed_dim, encoder.input_size, file_sha256(source))
    check_card_fits(card, settings, encoder.embed_dim, source)
    return encoder.to(device).eval(), card


def check_card_fits(card: ModelCard, settings: SimpleNamespace, embed_dim: int,
                    source: str | os.PathLike) -> None:
    """The card a checkpoint carries must describe the network its config rebuilds: a card
    edited apart from it would have galleries and exports say what the model is not."""
    facts = {"backbone": settings.backbone, "embed_dim": embed_dim,
             "batch_norm": settings.batch_norm, "photometric": settings.photometric}
    for name, value in facts.items():
        if getattr(card, name) != value:
            raise InputError(source, f"model card: {name} {getattr(card, name)!r} is not the "
                                     f"network's ({value!r})")


def check_weights_fit(model: nn.Module, state: dict, path: Path, backbone: str) -> None:
    """One line saying how a state dict fails to fit ``model`` (torch lists every key)."""
    import torch

    if not isinstance(state, dict):
        raise InputError(path, "not a g2cl training checkpoint (its model is not a state dict)")
    expected = model.state_dict()
    missing = [k for k in expected if k not in state]
    unexpected = [k for k in state if k not in expected]
    reshaped = [k for k in expected if k in state and (
        not isinstance(state[k], torch.Tensor) or state[k].shape != expected[k].shape)]
    if missing or unexpected or reshaped:
        first = (missing or unexpected or reshaped)[0]
        raise InputError(path, f"weights do not fit {backbone}: {len(missing)} missing, "
                               f"{len(unexpected)} unexpected and {len(reshaped)} of another "
                               f"shape (first: {first})")
