"""The README is a front page: small, every link and command real, its quick start run as written
(the training budget cut, the one change), and the documentation pages' commands checked too."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest

from tests.doc_commands import ROOT, check_text, shell_lines

README = ROOT / "README.md"
DOCS = ROOT / "docs"
LINK = re.compile(r"\]\(([^)\s#]+)(?:#([^)\s]+))?\)")
# The quick start trains for 6 epochs at 96 px, about a minute and a half here; the test trains
# one epoch at 32 px (appended, so click takes the later values) and runs every other line as is.
SHORT_TRAINING = " --epochs 1 --image-size 32"


def slug(heading: str) -> str:
    """The anchor MkDocs' toc (and GitHub) give a heading: lower case, punctuation dropped,
    spaces to hyphens."""
    text = re.sub(r"[^\w\s-]", "", heading.strip().lower())
    return re.sub(r"\s+", "-", text)


def anchors(page: Path) -> set[str]:
    return {slug(line.lstrip("#")) for line in page.read_text().splitlines() if line.startswith("#")}


def test_the_readme_is_at_most_12_kb():
    assert len(README.read_bytes()) <= 12 * 1024


def test_every_readme_link_and_anchor_exists():
    for target, anchor in LINK.findall(README.read_text()):
        if target.startswith("http"):
            continue
        path = ROOT / target
        assert path.exists(), target
        if anchor:
            assert anchor in anchors(path), f"{target}#{anchor}"


@pytest.mark.parametrize("page", [README, *sorted(DOCS.rglob("*.md"))], ids=lambda p: str(p.relative_to(ROOT)))
def test_every_command_shown_names_real_commands_and_options(page):
    assert check_text(page.read_text()) == []


def test_the_docs_extra_and_the_site_command_exist():
    text = README.read_text()
    assert ".venv/bin/pip install -e '.[docs]' && .venv/bin/mkdocs serve" in text
    pyproject = (ROOT / "pyproject.toml").read_text()
    assert re.search(r"^docs = \[", pyproject, re.M)
    assert "mkdocs build --strict" in (ROOT / ".ci" / "run").read_text()


def test_the_readme_test_command_is_what_ci_runs():
    first, second = shell_lines(README.read_text())[:2]
    assert first.startswith("./setup.sh && .venv/bin/python pipelines/train_region.py sample/banepa_sample.tif")
    assert second in (ROOT / ".ci" / "run").read_text()


def quick_start() -> list[str]:
    part = README.read_text().split("[start:quick-start]", 1)[1].split("[end:quick-start]", 1)[0]
    return shell_lines(part)


def _workspace(tmp_path: Path) -> Path:
    """A folder laid out like the repository for the quick start: the sample and an activate
    script that puts this interpreter's commands first on PATH."""
    (tmp_path / "sample").symlink_to(ROOT / "sample")
    bin_dir = tmp_path / ".venv" / "bin"
    bin_dir.mkdir(parents=True)
    (bin_dir / "activate").write_text(f'export PATH="{Path(sys.executable).parent}:$PATH"\n')
    return tmp_path


@pytest.mark.slow
def test_the_quick_start_runs_as_written(tmp_path):
    lines = quick_start()
    assert lines[0] == ". .venv/bin/activate" and any(line.startswith("g2cl track") for line in lines)
    script = "set -e\n" + "\n".join(line + SHORT_TRAINING if line.startswith("g2cl train") else line
                                    for line in lines)
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    result = subprocess.run(["bash", "-c", script], cwd=_workspace(tmp_path), env=env,
                            capture_output=True, text=True)
    assert result.returncode == 0, result.stderr[-3000:]

    photos = sorted((ROOT / "sample" / "flight").glob("*.JPG"))
    fixes = pd.read_csv(tmp_path / "runs" / "mine" / "fixes.csv")
    assert len(fixes) == len(photos) == 15 and fixes["error_m"].notna().all()
    metrics = json.loads((tmp_path / "runs" / "mine" / "eval" / "metrics.json").read_text())
    assert metrics["queries"] > 20
    track = json.loads((tmp_path / "runs" / "mine" / "track" / "metrics.json").read_text())
    assert track["frames"] == 15
    for name in ("track.csv", "track.gpkg", "track.gpx", "track.png"):
        assert (tmp_path / "runs" / "mine" / "track" / name).is_file(), name
