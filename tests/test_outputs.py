"""geotiles.outputs: a published folder and what describes it never disagree."""

from __future__ import annotations

import os

import pytest

from geotiles.errors import InputError
from geotiles.outputs import publish, recover, staged_folder
from geotiles.ownership import SCRATCH_MARK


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
    aside = tmp_path / ".run.k2j4abcd.old"  # mkdtemp's name, and the mark publish puts in it
    _folder(aside / "run", "results")
    (aside / SCRATCH_MARK).touch()
    recover(tmp_path / "run")
    assert (tmp_path / "run" / "f.txt").read_text() == "results" and not aside.exists()


def test_a_new_run_sees_the_recovered_folder_and_does_not_replace_it_unasked(tmp_path):
    _folder(tmp_path / ".data.x1y2z3w4.old" / "data", "kept")
    (tmp_path / ".data.x1y2z3w4.old" / SCRATCH_MARK).touch()
    with pytest.raises(InputError, match="has no manifest"):  # not ours, so not even --overwrite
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


def _tree(root):
    return sorted(str(p.relative_to(root)) for p in root.rglob("*"))


def test_a_staged_subtree_appears_whole_with_its_index_update(tmp_path):
    from geotiles.outputs import staged_subtree

    dataset = _folder(tmp_path / "ds", "index")
    updated = []
    with staged_subtree(dataset, "uav/ortho") as staged:
        assert staged.folder.parent == dataset and staged.folder.name.startswith(".uav-ortho.")
        assert staged.folder.name.endswith(".partial") and staged.target == dataset / "uav" / "ortho"
        (staged.folder / "h80").mkdir()
        (staged.folder / "h80" / "a.jpg").write_text("view")
        staged.then(lambda: updated.append(sorted(os.listdir(dataset / "uav" / "ortho"))))
        assert not (dataset / "uav").exists()  # nothing is in place before the end
    assert updated == [["h80"]]  # the update ran once the subtree was in place
    assert _tree(dataset) == ["f.txt", "uav", "uav/ortho", "uav/ortho/h80", "uav/ortho/h80/a.jpg"]


def test_a_failed_staged_subtree_leaves_no_staging_folder_and_no_half_subtree(tmp_path):
    from geotiles.outputs import staged_subtree

    dataset = _folder(tmp_path / "ds", "index")
    with pytest.raises(RuntimeError, match="renderer died"):
        with staged_subtree(dataset, "flights/ortho/random-s0") as staged:
            (staged.folder / "000").mkdir()
            (staged.folder / "000" / "f0000.jpg").write_text("half")
            staged.then(lambda: pytest.fail("no index update after a failure"))
            raise RuntimeError("renderer died")
    assert _tree(dataset) == ["f.txt"]
    assert sorted(os.listdir(tmp_path)) == ["ds"]  # nor its lock

    # An index update that fails after the swap puts the earlier subtree back.
    with staged_subtree(dataset, "uav/ortho") as staged:
        (staged.folder / "old.jpg").write_text("old")

    def failing_update():
        raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"):
        with staged_subtree(dataset, "uav/ortho") as staged:
            (staged.folder / "new.jpg").write_text("new")
            staged.then(failing_update)
    assert _tree(dataset) == ["f.txt", "uav", "uav/ortho", "uav/ortho/old.jpg"]


def test_a_staged_subtree_clears_the_partials_a_killed_run_left(tmp_path):
    from geotiles.outputs import staged_subtree

    dataset = _folder(tmp_path / "ds", "index")
    stale = _folder(dataset / ".uav-ortho.k1ll3dab.partial" / "h80", "half")
    (dataset / ".uav-ortho.k1ll3dab.partial" / SCRATCH_MARK).touch()  # as staged_subtree marks it
    other = _folder(dataset / ".uav-other.x1234567.partial", "another subtree's")
    (dataset / ".uav-other.x1234567.partial" / SCRATCH_MARK).touch()
    unmarked = _folder(dataset / ".uav-ortho.v1v2v3v4.partial", "the user's, not marked")
    with staged_subtree(dataset, "uav/ortho") as staged:
        assert not stale.exists() and staged.folder.exists()
        (staged.folder / "a.jpg").write_text("view")
    assert not (dataset / ".uav-ortho.k1ll3dab.partial").exists() and other.exists()
    assert (unmarked / "f.txt").read_text() == "the user's, not marked"
    assert not (dataset / "uav" / "ortho" / SCRATCH_MARK).exists()
    assert (dataset / "uav" / "ortho" / "a.jpg").read_text() == "view"


def test_staged_files_appear_together_or_not_at_all(tmp_path):
    from geotiles.outputs import staged_files

    (tmp_path / "a.txt").write_text("old")
    with pytest.raises(RuntimeError):
        with staged_files(tmp_path) as stage:
            stage("a.txt").write_text("new")
            stage("b.txt").write_text("new")
            raise RuntimeError("interrupted")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.txt"]  # no partial file left
    assert (tmp_path / "a.txt").read_text() == "old"
    with staged_files(tmp_path) as stage:
        first, second = stage("a.txt"), stage("b.txt")
        assert not first.exists()  # a writer may create the file itself (GDAL insists on it)
        first.write_text("new")
        second.write_text("new")
        assert not (tmp_path / "b.txt").exists()  # nothing is in place before the end
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.txt", "b.txt"]
    assert (tmp_path / "a.txt").read_text() == "new"
    assert (tmp_path / "b.txt").stat().st_mode & 0o777 == 0o666 & ~_umask()


def _umask():
    mask = os.umask(0)
    os.umask(mask)
    return mask


def test_the_leftovers_of_an_atomic_file_are_found_and_only_they(tmp_path):
    from geotiles.outputs import atomic_file, atomic_leftovers

    target = tmp_path / "tiles.parquet"
    with atomic_file(target) as temporary:
        temporary.write_text("x")
        assert atomic_leftovers(target) == [temporary]
    (tmp_path / ".tiles.k1ll3dab.partial.parquet").write_text("killed")
    (tmp_path / ".locations.k1ll3dab.partial.parquet").write_text("another file's")
    (tmp_path / ".tiles.my-notes.partial.parquet").write_text("a user's, named otherwise")
    assert atomic_leftovers(target) == [tmp_path / ".tiles.k1ll3dab.partial.parquet"]


def test_a_users_folder_named_like_an_aside_is_never_taken_for_one(tmp_path):
    _folder(tmp_path / ".run.backup12.old" / "run", "the user's")  # no mark: not publish's
    recover(tmp_path / "run")
    assert not (tmp_path / "run").exists()
    assert (tmp_path / ".run.backup12.old" / "run" / "f.txt").read_text() == "the user's"
