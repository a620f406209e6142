"""`import g2cl` exposes the notebook API, lazily: the names resolve to the library's own
functions, and importing the package does not load torch."""

from __future__ import annotations

import subprocess
import sys

import pytest

import g2cl


def test_every_public_name_is_the_library_function():
    from g2cl.deploy.engines import load_engine
    from g2cl.model.card import ModelCard
    from g2cl.position.localise import localise
    from g2cl.position.track import track_sequences
    from g2cl.search.gallery import build_gallery
    from g2cl.search.map import SearchMap

    assert g2cl.load_engine is load_engine and g2cl.build_gallery is build_gallery
    assert g2cl.localise is localise and g2cl.SearchMap is SearchMap
    assert g2cl.track_sequences is track_sequences and g2cl.ModelCard is ModelCard
    for name in g2cl.__all__:
        assert callable(getattr(g2cl, name)), name


def test_importing_the_package_is_light():
    code = "import sys, g2cl; print('torch' in sys.modules)"
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert result.stdout.strip() == "False"


def test_an_unknown_name_is_an_attribute_error():
    with pytest.raises(AttributeError, match="no_such_thing"):
        _ = g2cl.no_such_thing
