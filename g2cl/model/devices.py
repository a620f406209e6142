"""Which torch device a run uses: the one place where ``auto`` is resolved."""

from __future__ import annotations

from geotiles.errors import InputError

DEVICE_CHOICES = "auto, cpu, cuda or cuda:N"


def resolve_device(requested: str) -> str:
    """``auto`` becomes ``cuda`` when a GPU is visible, else ``cpu``; ``cpu``, ``cuda`` and
    ``cuda:N`` are kept. Anything else, or CUDA asked for where there is none, is an
    InputError that names the value."""
    import torch

    requested = str(requested).strip()
    if requested == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    kind, _, number = requested.partition(":")
    if kind not in ("cpu", "cuda") or (number and (kind == "cpu" or not number.isdigit())):
        raise InputError(None, f"device {requested!r} is not {DEVICE_CHOICES}")
    if kind == "cuda" and not torch.cuda.is_available():
        raise InputError(None, f"device {requested!r} asked for, but CUDA is not available here "
                               "(use --device cpu or auto)")
    return requested
