"""Training checkpoints: everything a run needs to continue exactly, or an encoder to be rebuilt.

A checkpoint is one ``torch.save`` file holding plain state dicts, the resolved config as a dict,
the epoch it completed, the RNG states and the epoch's metrics. It is read with
``weights_only=True``, so loading a checkpoint never runs code from the file; that is why the
RNG states are stored as tensors and tuples of ints rather than as numpy objects. The encoder is
rebuilt from the saved config with ``weights="random"`` and then loaded strictly, so no ImageNet
file is needed to use a trained model.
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

from .config import TrainConfig, config_from_dict, config_to_dict, validate
from .model import Encoder, build_encoder

CHECKPOINT_FORMAT = 1
REQUIRED_KEYS = ("format", "model", "optimizer", "scheduler", "epoch", "config", "rng_state")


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
    scheduler,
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
    content = {
        "format": CHECKPOINT_FORMAT,
        "model": unwrapped(model).state_dict(),
        "optimizer": optimizer.state_dict(),
        "scheduler": scheduler.state_dict(),
        "scaler": None if scaler is None else scaler.state_dict(),
        "epoch": int(epoch),
        "config": config_to_dict(config),
        "rng_state": rng_state,
        "metrics": dict(metrics),
    }
    with atomic_file(path) as temporary:
        torch.save(content, temporary)
    return path


def load_checkpoint(path: str | os.PathLike, device: str | torch.device = "cpu") -> dict:
    """The checkpoint's content, with its config as a :class:`TrainConfig` under "config".

    A run directory means its ``last.pt``: the model at the end of the planned schedule.
    ``best.pt`` (only in runs on an index with 'val' locations) is chosen on the 'val' views;
    name the file to use it. (Runs made before issue 13 chose it on the test views.)
    """
    path = Path(path)
    if path.is_dir():
        path = path / "last.pt"
    if not path.is_file():
        raise InputError(path, "checkpoint not found")
    try:
        content = torch.load(path, map_location=device, weights_only=True)
    except Exception as exc:  # torch.load raises many unrelated types for a foreign file
        # torch's own text advises weights_only=False, which would run code from the file.
        reason = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        if "weights_only" in reason or len(reason) > 160:
            reason = type(exc).__name__
        raise InputError(path, f"not a readable g2cl checkpoint, damaged or of another kind "
                               f"({reason})") from None
    if not isinstance(content, dict) or any(key not in content for key in REQUIRED_KEYS):
        raise InputError(path, "not a g2cl training checkpoint (keys missing)")
    if content["format"] != CHECKPOINT_FORMAT:
        raise InputError(path, f"checkpoint format {content['format']}, this version reads "
                               f"{CHECKPOINT_FORMAT}")
    if not isinstance(content["config"], dict):
        raise InputError(path, "not a g2cl training checkpoint (its config is not a mapping)")
    # Checkpoints older than the photometric setting fed their backbone the images as they were.
    content["config"] = config_from_dict({"photometric": "none", **content["config"]}, source=path)
    validate(content["config"], source=path)  # an unknown backbone, say, named inside the file
    content["path"] = path
    return content


def encoder_from_config(config: TrainConfig, weights: str | None = None) -> Encoder:
    return build_encoder(config.backbone, config.weights if weights is None else weights,
                         config.embed_dim, config.photometric, config.batch_norm)


def load_encoder(path: str | os.PathLike, device: str | torch.device = "cpu"
                 ) -> tuple[Encoder, TrainConfig]:
    """The trained encoder of a checkpoint (a file, or a run directory: its last.pt, see
    :func:`load_checkpoint`), in eval mode on ``device``, and the config it was trained with."""
    content = load_checkpoint(path, device="cpu")
    config = content["config"]
    encoder = encoder_from_config(config, weights="random")
    check_weights_fit(encoder, content["model"], content["path"], config.backbone)
    encoder.load_state_dict(content["model"])
    return encoder.to(device).eval(), config


def check_weights_fit(model: nn.Module, state: dict, path: Path, backbone: str) -> None:
    """One line saying how a state dict fails to fit ``model`` (torch lists every key)."""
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
