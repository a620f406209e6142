"""What the lower rooms need of an object a higher room makes, as a :class:`typing.Protocol`.

The search, the positioning and the evaluation embed images with an engine
(:class:`g2cl.deploy.engines.Engine`, torch or onnxruntime), which lives in a later room than they
do; they name it by what they use of it, :class:`Embedder`. Plain Python: no torch, no numpy at
run time.
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from pathlib import Path
from typing import TYPE_CHECKING, Protocol

if TYPE_CHECKING:
    import numpy as np
    from numpy.typing import ArrayLike

    from .card import ModelCard


class Embedder(Protocol):
    """A loaded encoder that embeds image files (:class:`g2cl.deploy.engines.Engine`): its card,
    what runs it (``kind``: "torch" or "onnx"), on which ``device``, and the model file it came
    from (None for an encoder held in memory)."""

    kind: str
    card: ModelCard
    device: str
    source: Path | None

    def embed_files(self, paths: Iterable[str | os.PathLike], *, headings: ArrayLike | None = None,
                    batch_size: int = 64, progress: bool = False,
                    view: str | None = None) -> np.ndarray:
        """(N, D) float32 embeddings of image files, each turned north-up by its heading (NaN:
        as is); ``view``: "satellite" (tiles) or "uav" (photos, frames)."""
        ...
