"""geotiles.outputs: a published folder and what describes it never disagree."""

from __future__ import annotations

import os

import pytest

from geotiles.outputs import OutputExists, publish, recover, staged_folder


def _folder(path, text):
    path.mkdir(parents=True)
    (path / "f.txt").write_text(text)
    return path


def test_a_failed_index_write_puts_the_old_folder_back(tmp_path):
    out = _folder(tmp_path / "views", "old")
    staging = _folder(tmp_path / ".views.new.partial", "new")

    def write_index():
        assert (out / "f.txt").read_text() == "new"  # runs after the swap
        raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"):
        publish(staging, out, then=write_index)
    assert (out / "f.txt").read_text() == "old" and (staging / "f.txt").read_text() == "new"
    assert sorted(p.name for p in tmp_path.iterdir()) == [".views.new.partial", "views"]


def test_a_swap_killed_between_its_renames_is_recovered(tmp_path):
    # What publish leaves when killed after moving the old folder aside, before the new one is in.
    aside = tmp_path / ".run.k2j4.old"
    _folder(aside / "run", "results")
    recover(tmp_path / "run")
    assert (tmp_path / "run" / "f.txt").read_text() == "results" and not aside.exists()


def test_a_new_run_sees_the_recovered_folder_and_does_not_replace_it_unasked(tmp_path):
    _folder(tmp_path / ".data.x1.old" / "data", "kept")
    with pytest.raises(OutputExists, match="already exists"):
        with staged_folder(tmp_path / "data", "test"):
            pass
    assert (tmp_path / "data" / "f.txt").read_text() == "kept"


def test_publish_replaces_and_removes_the_old_folder(tmp_path):
    out = _folder(tmp_path / "views", "old")
    publish(_folder(tmp_path / "staging", "new"), out)
    assert (out / "f.txt").read_text() == "new"
    assert sorted(os.listdir(tmp_path)) == ["views"]


def test_a_folder_made_under_another_runs_lock_is_in_use_not_ownerless(tmp_path):
    """Another process holds the lock and has made the folder, with the manifest's temporary
    file in it but not yet the manifest: a second owner is told the folder is in use (not that
    it has no manifest)."""
    import subprocess
    import sys

    from geotiles.outputs import OutputBusy, owned_folder

    out = tmp_path / "run"
    holder = subprocess.Popen(
        [sys.executable, "-c", "import sys, time; from pathlib import Path; "
         "from geotiles.outputs import locked\n"
         f"out = Path({str(out)!r})\n"
         "with locked(out):\n out.mkdir(); (out / '.manifest.partial').write_text('')\n"
         " print('ready', flush=True); time.sleep(60)"],
        stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "ready"
        with pytest.raises(OutputBusy, match="is in use"):
            with owned_folder(out, "train", overwrite=True):
                pass
    finally:
        holder.kill()
        holder.wait()
