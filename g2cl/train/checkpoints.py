"""Training checkpoints: everything a run needs to continue exactly, and its model's card.

The file's layout and its safe reading are :mod:`g2cl.model.checkpoint`'s; here a checkpoint is
written (atomically, with the card of the model being trained) and read back with its config as
a :class:`~g2cl.train.config.TrainConfig`, for a resume.
"""

from __future__ import annotations

import os
import random
from pathlib import Path

import numpy as np
import torch
from torch import nn

from geotiles.errors import InputError
from geotiles.outputs import atomic_file

from ..model.base import BASE_NAME, base_model
from ..model.card import CARD_KEY, ModelCard
from ..model.checkpoint import CHECKPOINT_FORMAT, architecture, check_weights_fit, checked_checkpoint, read_checkpoint
from ..model.encoder import Encoder, build_encoder
from ..model.torch_files import load_failure, torch_load
from .config import TrainConfig, config_from_dict, config_to_dict


def unwrapped(model: nn.Module) -> nn.Module:
    """The encoder inside a DistributedDataParallel wrapper (or the model itself)."""
    return model.module if isinstance(model, nn.parallel.DistributedDataParallel) else model


def capture_rng_state() -> dict:
    """The global RNG states of torch (CPU and every CUDA device), numpy and Python."""
    kind, keys, position, has_gauss, cached_gaussian = np.random.get_state()
    python_version, python_state, python_gauss = random.getstate()
    return {
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
        "numpy": {
            "kind": kind,
            "keys": torch.from_numpy(keys.astype(np.int64)),
            "position": int(position),
            "has_gauss": int(has_gauss),
            "cached_gaussian": float(cached_gaussian),
        },
        "python": {"version": python_version, "state": list(python_state), "gauss": python_gauss},
    }


def restore_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    if state["cuda"] and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])
    numpy_state = state["numpy"]
    np.random.set_state((
        numpy_state["kind"],
        numpy_state["keys"].numpy().astype(np.uint32),
        numpy_state["position"],
        numpy_state["has_gauss"],
        numpy_state["cached_gaussian"],
    ))
    python_state = state["python"]
    random.setstate((python_state["version"], tuple(python_state["state"]), python_state["gauss"]))


def save_checkpoint(
    path: str | os.PathLike,
    *,
    model: nn.Module,
    optimizer: torch.optim.Optimizer,
    scheduler: torch.optim.lr_scheduler.LRScheduler,
    epoch: int,
    config: TrainConfig,
    rng_state: dict,
    metrics: dict,
    scaler: torch.amp.GradScaler | None = None,
) -> Path:
    """Write a checkpoint atomically: a reader sees the previous file or the new one, never half.

    ``epoch`` is the number of epochs completed. ``scaler`` is the fp16 GradScaler, if any.
    """
    path = Path(path)
    encoder = unwrapped(model)
    content = {
        "format": CHECKPOINT_FORMAT,
        "model": encoder.state_dict(),
        "optimizer": optimizer.state_dict(),
        "scheduler": scheduler.state_dict(),
        "scaler": None if scaler is None else scaler.state_dict(),
        "epoch": int(epoch),
        "config": config_to_dict(config),
        CARD_KEY: model_card(config, encoder).to_dict(),
        "rng_state": rng_state,
        "metrics": dict(metrics),
    }
    with atomic_file(path) as temporary:
        torch.save(content, temporary)
    return path


def model_card(config: TrainConfig, encoder: Encoder) -> ModelCard:
    """The card of ``encoder`` trained with ``config`` (no file hash: the checkpoint holding it
    cannot hold its own)."""
    return ModelCard.from_settings(config, embed_dim=encoder.embed_dim,
                                   image_size=config.image_size or encoder.input_size)


def load_checkpoint(path: str | os.PathLike, device: str | torch.device = "cpu") -> dict:
    """The checkpoint's content (:func:`g2cl.model.checkpoint.read_checkpoint`), its config as a
    checked :class:`TrainConfig` under "config" (a resume continues with it).

    A run directory means its ``last.pt``: the model at the end of the planned schedule.
    ``best.pt`` (only in runs on an index with 'val' locations) is chosen on the 'val' views;
    name the file to use it.
    """
    content = read_checkpoint(path, device=device)
    source = content["path"]
    # Checkpoints older than the photometric setting fed their backbone the images as they were.
    # Checked as it is built: an unknown backbone, say, named inside the file.
    content["config"] = config_from_dict({"photometric": "none", **content["config"]},
                                         source=source)
    return content


def restore_training(checkpoint: dict, encoder: Encoder, optimizer: torch.optim.Optimizer,
                     scheduler: torch.optim.lr_scheduler.LRScheduler,
                     scaler: torch.amp.GradScaler | None) -> None:
    """A resumed run's states (:func:`load_checkpoint`'s content) loaded into its objects; a
    state that does not fit them (a checkpoint edited, or of another run's shape) is one
    InputError naming the file, not torch's list of every key."""
    source = checkpoint["path"]
    check_weights_fit(encoder, checkpoint["model"], source, checkpoint["config"].backbone)
    try:
        encoder.load_state_dict(checkpoint["model"])
        optimizer.load_state_dict(checkpoint["optimizer"])
        scheduler.load_state_dict(checkpoint["scheduler"])
        if scaler is not None and checkpoint.get("scaler") is not None:
            scaler.load_state_dict(checkpoint["scaler"])
        restore_rng_state(checkpoint["rng_state"])
    except (KeyError, ValueError, TypeError, RuntimeError, IndexError, AttributeError) as exc:
        raise InputError(source, f"not a g2cl checkpoint this run can resume from "
                                 f"({load_failure(exc)})") from None


def encoder_from_config(config: TrainConfig, weights: str | None = None) -> Encoder:
    """The encoder ``config`` trains: its backbone with ``weights`` (default: the config's).

    ``weights`` may name a trained g2cl model (a checkpoint, or "base": the shipped base model,
    :mod:`g2cl.model.base`): the whole encoder then starts from it, which must be of the
    network the config describes (backbone, projection, photometric and batch-norm modes)."""
    weights = config.weights if weights is None else weights
    if weights == BASE_NAME:
        weights = os.fspath(base_model())
    trained = _g2cl_model(weights)
    if trained is None:
        return build_encoder(config.backbone, weights, config.embed_dim, config.photometric,
                             config.batch_norm)
    return _encoder_from_model(config, trained)


def _g2cl_model(weights: str) -> dict | None:
    """The content of ``weights`` where it is a g2cl checkpoint, else None (a weights file in
    a backbone's own layout, or a name)."""
    if weights in ("imagenet", "random") or not Path(weights).is_file() \
            or Path(weights).suffix == ".safetensors":
        return None
    content = torch_load(weights, "weights file")
    if isinstance(content, dict) and all(key in content for key in ("format", "config", "model")):
        return checked_checkpoint(content, Path(weights))
    return None


def _encoder_from_model(config: TrainConfig, content: dict) -> Encoder:
    source = content["path"]
    settings = architecture(content["config"], source)
    for name in ("backbone", "embed_dim", "photometric", "batch_norm"):
        theirs, ours = getattr(settings, name), getattr(config, name)
        if theirs != ours:
            raise InputError(source, f"is a model of {name} {theirs}, this run's {name} is "
                                     f"{ours}: a run that starts from a model keeps its {name}")
    encoder = build_encoder(config.backbone, "random", config.embed_dim, config.photometric,
                            config.batch_norm)
    check_weights_fit(encoder, content["model"], source, config.backbone)
    encoder.load_state_dict(content["model"])
    return encoder
