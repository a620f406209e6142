"""Tables and JSON written so that they read back exactly (pandas and json only)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pandas as pd


def write_csv(frame: pd.DataFrame, path: str | os.PathLike) -> None:
    # pandas writes floats at round-trip precision, so every score and coordinate reads back
    # bit for bit and metrics recomputed from the file equal the ones computed in memory.
    frame.to_csv(path, index=False)


def write_json(data: dict, path: str | os.PathLike) -> None:
    """``data`` as indented JSON; NaN or infinity is an error, not invalid JSON."""
    Path(path).write_text(json.dumps(data, indent=2, sort_keys=False, allow_nan=False) + "\n")
