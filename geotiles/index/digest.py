"""A digest of some rows of an index: what another file built from them (a gallery) records, so
that it can tell later whether the index still holds those rows as they were.

The Parquet copy's digests (:mod:`geotiles.index_parquet`) cover a whole layer as written, so
any new tile (a flight added by ``geotiles fly``) changes them; this one covers only the rows
and columns given, by value: the same values give the same digest whatever the frame's memory
layout, dtype width or source (GeoPackage or Parquet copy).
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence

import numpy as np
import pandas as pd
import pyarrow as pa


def rows_digest(frame: pd.DataFrame, columns: Sequence[str]) -> str:
    """32 hex digits over ``columns`` of ``frame``, row order included: numbers as float64 (null
    as NaN, -0 as 0), anything else as text."""
    digest = hashlib.blake2b(digest_size=16)
    for name in columns:
        values = frame[name]
        digest.update(f"{name}:{len(values)}:".encode())
        if pd.api.types.is_numeric_dtype(values) and not pd.api.types.is_bool_dtype(values):
            numbers = values.to_numpy(dtype=np.float64, na_value=np.nan) + 0.0  # -0.0 -> 0.0
            numbers[np.isnan(numbers)] = np.nan  # one NaN bit pattern
            digest.update(numbers.tobytes())
            continue
        text = pa.array(values.astype(str), pa.large_string())
        if isinstance(text, pa.ChunkedArray):
            text = text.combine_chunks()
        if len(text) == 0:
            continue
        # The values' own bytes: a slice of a larger array carries an offset into shared buffers.
        offsets = np.frombuffer(text.buffers()[1], np.int64)[text.offset:text.offset + len(text) + 1]
        data = np.frombuffer(text.buffers()[2] or b"", np.uint8)[offsets[0]:offsets[-1]]
        digest.update((offsets - offsets[0]).tobytes())
        digest.update(data.tobytes())
    return digest.hexdigest()
