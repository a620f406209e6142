"""Reading a torch file (a checkpoint, a weights file) without running code from it, and one
message for every file that fails: what the file is not, and why in a few words.

Every ``torch.load`` of this project goes through :func:`torch_load`, with ``weights_only=True``:
a pickle that names Python functions or classes (the way a crafted file runs code) is refused,
never loaded. torch's own message for such a file advises loading it with
``weights_only=False``, which would run that code; that advice, torch's warnings about pickle
protocols, and the file's contents (the names the pickle holds) never reach the user.
"""

from __future__ import annotations

import os
import pickle
import warnings
from pathlib import Path
from typing import TYPE_CHECKING

from geotiles.errors import InputError

if TYPE_CHECKING:
    import torch

# Words of torch's messages that introduce its advice (or that of its issue tracker).
ADVICE = ("weights_only", "trusted source", "trust the source", "file an issue", "torch.load",
          "add_safe_globals", "safe_globals")


def load_failure(exc: BaseException) -> str:
    """Why a torch file could not be loaded, in a few words: none of torch's advice (to load it
    with ``weights_only=False``, which would run code from the file) and none of its content."""
    text = str(exc)
    if isinstance(exc, pickle.UnpicklingError):
        if "GLOBAL" in text or "global" in text:
            return ("it holds Python objects besides tensors, which are not loaded since "
                    "loading them could run code from the file")
        return "not a pickle of tensors"
    if isinstance(exc, EOFError):
        return "it ends too early"
    if "zip archive" in text or "PytorchStreamReader" in text:
        return "not a zip archive as torch writes them"
    first = text.splitlines()[0] if text else ""
    if not first or len(first) > 160 or any(word in text for word in ADVICE):
        return type(exc).__name__
    return first


def failed_load(path: str | os.PathLike, what: str, exc: BaseException) -> InputError:
    """The one error of a file that does not load as ``what`` ("g2cl checkpoint", ...)."""
    return InputError(path, f"not a readable {what}, damaged or of another kind "
                            f"({load_failure(exc)})")


def torch_load(path: str | os.PathLike, what: str,
               map_location: str | torch.device = "cpu") -> object:
    """``torch.load(path, weights_only=True)``; any failure is :func:`failed_load`'s error."""
    import torch

    with warnings.catch_warnings():
        # torch warns of pickle protocols it may not read, in lines of advice of its own.
        warnings.simplefilter("ignore")
        try:
            return torch.load(Path(path), map_location=map_location, weights_only=True)
        except Exception as exc:  # torch.load raises many unrelated types for a foreign file
            raise failed_load(path, what, exc) from None
