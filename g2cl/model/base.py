"""The base model: one encoder trained on every development region, shipped in the package.

It is the model a command uses when none is named (``g2cl gallery build``, ``g2cl localise``,
``g2cl track``), the weights ``g2cl train --weights base`` and ``train_region.py --from-base``
start from, and the model of ``pipelines/localise_region.py``. ``python -m benchmarks.train_base``
rebuilds it; ``base/MODEL_CARD.md`` says what it was trained on, how, what it measures on
regions it never saw, and the file's sha256.

The file is a training checkpoint (:mod:`g2cl.model.checkpoint`) slimmed for shipping: the
encoder's floating-point tensors in float16 (loaded back into a float32 network), no optimiser,
schedule or RNG state (it starts runs, it does not resume one), and a ``base`` entry with its
format and the facts of its training. A file of another base format is refused by name.
"""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import TYPE_CHECKING

from geotiles.errors import InputError
from geotiles.outputs import atomic_file

from .checkpoint import BASE_FORMAT, BASE_KEY, file_sha256

if TYPE_CHECKING:
    import torch

BASE_FOLDER = Path(__file__).with_name("base")
BASE_MODEL = BASE_FOLDER / "g2cl_base.pt"
MODEL_CARD = BASE_FOLDER / "MODEL_CARD.md"
# The name that asks for it where a weights file or a model is given (g2cl train --weights base).
BASE_NAME = "base"
# The card's line that names the file's digest: "sha256: `<64 hex digits>`".
SHA256_LINE = re.compile(r"^sha256: `([0-9a-f]{64})`$", re.MULTILINE)


def base_model() -> Path:
    """The shipped base model's file; an InputError where this copy of the package lacks it."""
    if not BASE_MODEL.is_file():
        raise InputError(BASE_MODEL, "the base model is not installed with this copy of g2cl: "
                                     "give a model (--checkpoint), or rebuild it with "
                                     "python -m benchmarks.train_base")
    return BASE_MODEL


def model_or_base(model: str | os.PathLike | None) -> Path:
    """The model ``model`` names, or the shipped base model where it names none."""
    return base_model() if model is None else Path(model)


def card_sha256(card: str | os.PathLike = MODEL_CARD) -> str:
    """The sha256 the model card names."""
    match = SHA256_LINE.search(Path(card).read_text())
    if match is None:
        raise InputError(card, "names no sha256 (a line `sha256: `<hex>``)")
    return match.group(1)


def _half(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    return {name: tensor.half() if tensor.is_floating_point() else tensor
            for name, tensor in state.items()}


def slim_checkpoint(source: str | os.PathLike, target: str | os.PathLike, facts: dict) -> str:
    """Write the checkpoint ``source`` as a base model file ``target`` (module docstring), with
    ``facts`` (its regions, recipe, figures) in its ``base`` entry; its sha256."""
    import torch

    from .checkpoint import read_checkpoint

    content = read_checkpoint(source)
    content.pop("path")
    slim = {**content, "model": _half(content["model"]), "optimizer": {}, "scheduler": {},
            "rng_state": {}, "metrics": {}, BASE_KEY: {"format": BASE_FORMAT, **facts}}
    with atomic_file(target) as tmp:
        torch.save(slim, tmp)
    return file_sha256(target)
