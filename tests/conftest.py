"""Fixtures shared by several test files."""

from __future__ import annotations

import os
import tempfile

import pytest

# The key that vouches for the outputs' lists of files (geotiles.ownership) lives in a folder of
# the session's own, not in the user's ~/.config; commands run as subprocesses inherit it.
os.environ.setdefault("GEOTILES_G2CL_CONFIG", tempfile.mkdtemp(prefix="geotiles-g2cl-config-"))


@pytest.fixture
def one_thread():
    """Torch on one thread: the suite runs two workers on two cores."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
