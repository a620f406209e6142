"""Bad input on the output side, table-driven like tests/test_bad_input.py (its Case and
run_case): forged manifests, outputs of another command, a user's files inside an output, device
files and FIFOs, ``--out .``; and, outside the table, signals after the publish, a full disk
(RLIMIT_FSIZE) and the legitimate updates that must keep an output's list of files true.

Every table case ends with one line naming the problem, exit code 1, no traceback, and the
world - every file's bytes and mode, FIFOs and links by what they are - exactly as before.
"""

from __future__ import annotations

import errno
import hashlib
import hmac
import json
import os
import resource
import shutil
import signal
import stat
import subprocess
import sys
from pathlib import Path

import pytest
from click.testing import CliRunner

from geotiles import journal
from geotiles.cli import main as geotiles_main
from geotiles.cut import CutOptions, cut
from geotiles.errors import InputError
from geotiles.outputs import (
    MANIFEST,
    TOOL,
    atomic_file,
    check_destination,
    check_owned,
    failure_message,
    locked,
    owned_folder,
    write_manifest,
)
from geotiles.ownership import LISTING, key_file, refuse_special_arguments, special_kind
from tests.rasters import position_raster
from tests.test_bad_input import G2, LAT0, LON0, Case, assert_one_line, run_case, world  # noqa: F401 (the fixture)
from tests.test_data import make_dataset

REPO = Path(__file__).resolve().parents[1]
OPTIONS = CutOptions(scales=1, spacing_m=20, size_m=60, tile_px=32)
CUT_ARGS = ["--size", "60", "--spacing", "20", "--tile-px", "32", "--scales", "1", "-q"]

pytestmark = pytest.mark.usefixtures("one_thread")


def listed(folder: Path) -> list[tuple[str, str]]:
    """The entries of a folder's list of files, after checking the manifest vouches for them."""
    manifest = json.loads((folder / MANIFEST).read_text())
    raw = (folder / LISTING).read_bytes()
    files = manifest["files"]
    assert {k: files[k] for k in ("count", "sha256")} == {
        "count": raw.count(b"\n"), "sha256": hashlib.sha256(raw).hexdigest()}
    assert files["mac"] == hmac.new(bytes.fromhex(key_file().read_text().strip()),
                                    f"{files['count']}:{files['sha256']}".encode(),
                                    hashlib.sha256).hexdigest()
    return [tuple(line.split("\t", 1)[::-1]) for line in raw.decode().splitlines()]


def on_disk(folder: Path) -> list[tuple[str, str]]:
    """What a folder holds, walked independently of the code under test: (path, size) of each
    file, (path, 'owned') of a subfolder with its own manifest, in the order the list keeps."""
    found = []
    for path in folder.rglob("*"):
        relative = path.relative_to(folder)
        if any((folder / Path(*relative.parts[:i]) / MANIFEST).exists()
               for i in range(1, len(relative.parts))):
            continue  # inside a folder with its own manifest
        if path.is_dir() and (path / MANIFEST).exists():
            found.append((relative.as_posix(), "owned"))
        elif not path.is_dir() and relative.as_posix() not in (MANIFEST, LISTING):
            info = path.lstat()
            found.append((relative.as_posix(), f"{info.st_size}:{info.st_mtime_ns}"))
    return sorted(found, key=lambda entry: entry[0].split("/"))


def assert_list_is_true(folder: Path) -> None:
    assert listed(folder) == on_disk(folder)
    for name, value in listed(folder):
        if value == "owned":
            assert_list_is_true(folder / name)


def state(root: Path) -> dict[str, tuple]:
    """Every entry under ``root``: a file's digest and mode, a folder's mode, a link's target, a
    FIFO or device by its kind (never opened: reading a FIFO waits forever)."""
    found = {}
    for path in sorted(root.rglob("*")):
        mode = path.lstat().st_mode
        if stat.S_ISLNK(mode):
            found[str(path)] = ("link", os.readlink(path))
        elif stat.S_ISREG(mode):
            found[str(path)] = (hashlib.sha256(path.read_bytes()).hexdigest(), mode)
        else:
            found[str(path)] = ("dir" if stat.S_ISDIR(mode) else "special", mode)
    return found


# --- the world of outputs -----------------------------------------------------------------------


def _forged(folder: Path, files: dict | None = None, listing: str | None = None) -> None:
    folder.mkdir()
    (folder / "thesis.txt").write_text("four years of work\n")
    manifest = {"tool": TOOL, "made_by": "geotiles cut", **({"files": files} if files else {})}
    (folder / MANIFEST).write_text(json.dumps(manifest))
    if listing is not None:
        (folder / LISTING).write_text(listing)


@pytest.fixture(scope="module")
def outputs_world(world, tmp_path_factory) -> Path:  # noqa: F811 (world: the shared fixture)
    root = tmp_path_factory.mktemp("outputs")
    (root / "inputs").mkdir()
    position_raster(root / "inputs" / "ortho.tif", "EPSG:32633", LON0, LAT0, extent_m=200, res_m=1.0)
    cut([root / "inputs" / "ortho.tif"], root / "ds", OPTIONS)
    shutil.copytree(world / "models", root / "models")
    shutil.copytree(world / "small", root / "small")
    shutil.copytree(world / "galleries" / "good", root / "gallery")
    for name in ("notes", "deep", "changed", "legacy", "cwd"):
        shutil.copytree(root / "ds", root / name)
    (root / "notes" / "notes.txt").write_text("my field notes\n")
    (root / "deep" / "satellite" / "notes.txt").write_text("my field notes\n")
    tile = next((root / "changed" / "satellite").rglob("*.jpg"))
    tile.write_bytes(tile.read_bytes() + b"an edit of the user's")
    manifest = json.loads((root / "legacy" / MANIFEST).read_text())
    del manifest["files"]  # as the manifests of earlier versions were
    (root / "legacy" / MANIFEST).write_text(json.dumps(manifest))
    (root / "legacy" / LISTING).unlink()
    _forged(root / "thesis")
    _forged(root / "thesis_listed", {"count": 1, "sha256": "0" * 64}, "3\tthesis.txt\n")
    size = len("four years of work\n")
    _forged(root / "thesis_unvouched", {"count": 1, "sha256": "0" * 64}, f"{size}\tthesis.txt\n")
    # A forger who recomputes the list's sha256 (anyone can) still lacks the key of its mac.
    forged_list = f"{size}\tthesis.txt\n"
    _forged(root / "thesis_rehashed", {"count": 1, "sha256": hashlib.sha256(forged_list.encode()).hexdigest(),
                                       "mac": "0" * 64}, forged_list)
    (root / "lookalikes").mkdir()  # a user's files named like this project's leftovers
    (root / "lookalikes" / ".thesis.docx.old").write_text("a draft\n")
    (root / "lookalikes" / ".photos.lock").mkdir()
    (root / "lookalikes" / ".photos.lock" / "a.jpg").write_bytes(b"a photo")
    (root / "lookalikes" / ".ds.backup12.old").mkdir()  # a scratch folder's name, not its mark
    (root / "lookalikes" / ".ds.backup12.old" / "thesis.docx").write_text("the thesis\n")
    (root / "lookalikes" / ".new.v1.partial").mkdir()
    (root / "lookalikes" / ".new.v1.partial" / "draft.txt").write_text("a draft\n")
    cut([root / "inputs" / "ortho.tif"], root / "lookalikes" / "ds", OPTIONS)
    (root / "lookalikes" / ".ds.lock").write_text("my notes on the lock\n")
    shutil.copytree(root / "ds", root / "dotted")
    (root / "dotted" / ".thesis.docx.old").write_text("a draft\n")
    (root / "dotted" / ".photos.lock").mkdir()
    (root / "dotted" / ".photos.lock" / "a.jpg").write_bytes(b"a photo")
    (root / "user_folder").mkdir()
    (root / "user_folder" / "notes.txt").write_text("precious\n")
    (root / "empty").mkdir()
    os.mkfifo(root / "fifo")
    os.mkfifo(root / "fifo.onnx")
    (root / "null").symlink_to("/dev/null")
    return root


ORTHO = lambda w, *rest: [str(w / "inputs" / "ortho.tif"), *rest]  # noqa: E731
MODEL = lambda w: ["--checkpoint", str(w / "models" / "good.pt")]  # noqa: E731
NOT_OURS = r"which geotiles cut did not write; move it away or choose another output$"

CASES = {
    # --- a forged manifest gains nothing
    "cut/forged manifest beside a thesis, --overwrite": Case(
        "geotiles", lambda w: ["cut", *ORTHO(w, "--out", str(w / "thesis"), "--overwrite")],
        r"thesis: holds thesis\.txt, and its manifest .* lists no files"),
    "cut/forged list naming the thesis at another size": Case(
        "geotiles", lambda w: ["cut", *ORTHO(w, "--out", str(w / "thesis_listed"), "--overwrite")],
        r"has a list of files \(\.geotiles-g2cl\.files\) that its manifest does not vouch for"),
    "cut/forged list its manifest does not vouch for": Case(
        "geotiles", lambda w: ["cut", *ORTHO(w, "--out", str(w / "thesis_unvouched"), "--overwrite")],
        r"has a list of files \(\.geotiles-g2cl\.files\) that its manifest does not vouch for"),
    "train/forged manifest beside a thesis, --overwrite": Case(
        "g2cl", lambda w: ["train", "--index", str(w / "small"), "--out", str(w / "thesis"), "--overwrite",
                           "--batch-size", "8", *G2], r"was made by geotiles cut, not by g2cl train"),
    "cut/forged list with its sha256 recomputed": Case(
        "geotiles", lambda w: ["cut", *ORTHO(w, "--out", str(w / "thesis_rehashed"), "--overwrite")],
        r"has a list of files \(\.geotiles-g2cl\.files\) that its manifest does not vouch for"),
    "cut/a user's .NAME.old file and .NAME.lock folder inside a dataset, --overwrite": Case(
        "geotiles", lambda w: ["cut", *ORTHO(w, "--out", str(w / "dotted"), "--overwrite")],
        r"dotted: holds \.photos\.lock/a\.jpg, " + NOT_OURS),
    "cut/a user's .NAME.lock file beside a dataset": Case(
        "geotiles", lambda w: ["cut", *ORTHO(w, "--out", str(w / "lookalikes" / "ds"), "--overwrite")],
        r"\.ds\.lock: is the lock of ds but not a lock file of geotiles/g2cl"),
    "cut/manifest of an older version": Case(
        "geotiles", lambda w: ["cut", *ORTHO(w, "--out", str(w / "legacy"), "--overwrite")],
        r"legacy: holds index\.gpkg, and its manifest .* lists no files .*remove it yourself"),
    # --- an output of another command
    "gallery build/--out a dataset, --overwrite": Case(
        "g2cl", lambda w: ["gallery", "build", *MODEL(w), "--index", str(w / "small"), "--out", str(w / "ds"),
                           "--overwrite", *G2], r"ds: was made by geotiles cut, not by g2cl gallery build"),
    "evaluate/--out a dataset, --overwrite": Case(
        "g2cl", lambda w: ["evaluate", *MODEL(w), "--index", str(w / "small"), "--out", str(w / "ds"),
                           "--overwrite", *G2], r"was made by geotiles cut, not by g2cl evaluate"),
    "cut/--out a gallery, --overwrite": Case(
        "geotiles", lambda w: ["cut", *ORTHO(w, "--out", str(w / "gallery"), "--overwrite")],
        r"was made by g2cl gallery build, not by geotiles cut"),
    "train_region/--out a dataset, --overwrite": Case(
        "pipelines/train_region.py", lambda w: [*ORTHO(w, "--out", str(w / "ds"), "--overwrite", "-q")],
        r"was made by geotiles cut, not by pipelines/train_region\.py", marks=(pytest.mark.slow,)),
    # --- a user's file inside an output
    "cut/notes.txt added to a dataset, --overwrite": Case(
        "geotiles", lambda w: ["cut", *ORTHO(w, "--out", str(w / "notes"), "--overwrite")],
        r"holds notes\.txt, " + NOT_OURS),
    "cut/notes.txt added, no --overwrite: no advice to use it": Case(
        "geotiles", lambda w: ["cut", *ORTHO(w, "--out", str(w / "notes"))], r"holds notes\.txt, " + NOT_OURS),
    "cut/notes.txt deep inside a dataset, --overwrite": Case(
        "geotiles", lambda w: ["cut", *ORTHO(w, "--out", str(w / "deep"), "--overwrite")],
        r"holds satellite/notes\.txt, " + NOT_OURS),
    "cut/a tile the user edited, --overwrite": Case(
        "geotiles", lambda w: ["cut", *ORTHO(w, "--out", str(w / "changed"), "--overwrite")],
        r"holds satellite/.*\.jpg, changed since geotiles cut wrote it"),
    "train_region/a user's folder, no --overwrite: no advice to use it": Case(
        "pipelines/train_region.py", lambda w: [*ORTHO(w, "--out", str(w / "user_folder"), "-q")],
        r"has no manifest .*choose another output$", marks=(pytest.mark.slow,)),
    # --- a file of an output made by another command
    "localise/--out the index of its own --index, --overwrite": Case(
        "g2cl", lambda w: ["localise", str(w / "small" / "L000_uav_80.jpg"), *MODEL(w), "--index", str(w / "small"),
                           "--out", str(w / "ds" / "index.gpkg"), "--overwrite", *G2],
        r"ds/index\.gpkg: is part of \S*ds, made by geotiles cut, so --overwrite will not replace it"),
    "localise/--out a dataset's manifest, --overwrite": Case(
        "g2cl", lambda w: ["localise", str(w / "small" / "L000_uav_80.jpg"), *MODEL(w), "--index", str(w / "small"),
                           "--out", str(w / "ds" / MANIFEST), "--overwrite", *G2], r"is part of \S*ds, made by"),
    "localise/--out a gallery's tiles.csv, --overwrite": Case(
        "g2cl", lambda w: ["localise", str(w / "small" / "L000_uav_80.jpg"), *MODEL(w), "--index", str(w / "small"),
                           "--out", str(w / "gallery" / "tiles.csv"), "--overwrite", *G2],
        r"gallery/tiles\.csv: is part of \S*gallery, made by g2cl gallery build"),
    # --- devices, FIFOs, sockets
    "cut/--out a FIFO": Case("geotiles", lambda w: ["cut", *ORTHO(w, "--out", str(w / "fifo"))],
                             r"--out \S*fifo: is a FIFO \(named pipe\), not a file or folder"),
    "cut/a FIFO as the raster": Case("geotiles", lambda w: ["cut", str(w / "fifo"), "--out", str(w / "o")],
                                     r"fifo: is a FIFO \(named pipe\)"),
    "simulate/--out=FIFO": Case("geotiles", lambda w: ["simulate", *ORTHO(w, f"--out={w / 'fifo'}")],
                                r"--out \S*fifo: is a FIFO"),
    "degrade/--out a FIFO, --overwrite": Case(
        "geotiles", lambda w: ["degrade", *ORTHO(w, "--out", str(w / "fifo"), "--overwrite")],
        r"--out \S*fifo: is a FIFO"),
    "degrade/--out a link to /dev/null, --overwrite": Case(
        "geotiles", lambda w: ["degrade", *ORTHO(w, "--out", str(w / "null"), "--overwrite")],
        r"null: is a link to a character device \(/dev/null\)"),
    "export/--out a FIFO": Case("g2cl", lambda w: ["export", str(w / "models" / "good.pt"), "--out",
                                                   str(w / "fifo.onnx"), "--overwrite"], r"fifo\.onnx: is a FIFO"),
    "localise/--out a FIFO": Case(
        "g2cl", lambda w: ["localise", str(w / "small" / "L000_uav_80.jpg"), *MODEL(w), "--index", str(w / "small"),
                           "--out", str(w / "fifo"), "--overwrite", *G2], r"--out \S*fifo: is a FIFO"),
    "track/--frames a FIFO": Case(
        "g2cl", lambda w: ["track", *MODEL(w), "--index", str(w / "small"), "--frames", str(w / "fifo"),
                           "--out", str(w / "o"), *G2], r"--frames \S*fifo: is a FIFO"),
    "train_region/--out a FIFO": Case(
        "pipelines/train_region.py", lambda w: [*ORTHO(w, "--out", str(w / "fifo"), "-q")],
        r"--out \S*fifo: is a FIFO", marks=(pytest.mark.slow,)),
    # --- the current folder
    "cut/--out . inside an earlier output, --overwrite": Case(
        "geotiles", lambda w: ["cut", *ORTHO(w, "--out", ".", "--overwrite")], r"cwd: is the current folder",
        cwd="cwd"),
    "cut/--out . in an empty folder": Case(
        "geotiles", lambda w: ["cut", *ORTHO(w, "--out", ".")], r"empty: is the current folder", cwd="empty"),
}


@pytest.mark.parametrize("name", [pytest.param(n, marks=c.marks) for n, c in CASES.items()])
def test_bad_output(name, outputs_world, monkeypatch):
    case = CASES[name]
    before = state(outputs_world)
    code, stderr, ended = run_case(case, outputs_world, monkeypatch)
    assert_one_line(case, code, stderr, ended)
    assert state(outputs_world) == before, "an input changed or something was left behind"


def test_the_same_overwrite_works_once_the_users_file_is_moved_away(outputs_world, tmp_path):
    folder = tmp_path / "ds"
    shutil.copytree(outputs_world / "notes", folder)
    args = ["cut", str(outputs_world / "inputs" / "ortho.tif"), *CUT_ARGS, "--out", str(folder), "--overwrite"]
    assert CliRunner().invoke(geotiles_main, args).exit_code == 1
    (folder / "notes.txt").rename(tmp_path / "notes.txt")
    result = CliRunner().invoke(geotiles_main, args)
    assert result.exit_code == 0, result.output
    assert_list_is_true(folder)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds", "notes.txt"]


# --- the rules as functions ---------------------------------------------------------------------


def test_dev_null_is_refused_before_anything_could_write_it(outputs_world, monkeypatch):
    """Run as root, a write to /dev/null's place would replace the system's device: the refusal
    comes first, and a rename onto anything in /dev is made to fail loudly in case it did not."""
    real_replace = os.replace

    def guarded(source, target, *args, **kwargs):
        assert not os.path.abspath(target).startswith("/dev/"), "a rename onto /dev"
        return real_replace(source, target, *args, **kwargs)

    monkeypatch.setattr(os, "replace", guarded)
    assert special_kind("/dev/null") == "a character device"
    for folder in (True, False):
        with pytest.raises(InputError, match="/dev/null: is a character device"):
            check_destination("/dev/null", overwrite=True, folder=folder)
    with pytest.raises(InputError, match=r"^--out /dev/null: is a character device, not a file"):
        refuse_special_arguments(["degrade", "x.tif", "--out", "/dev/null", "--overwrite"])
    result = CliRunner().invoke(geotiles_main, ["degrade", str(outputs_world / "inputs" / "ortho.tif"),
                                                "--out", "/dev/null", "--overwrite"])
    assert result.exit_code == 1 and "--out /dev/null: is a character device" in result.output
    assert stat.S_ISCHR(os.stat("/dev/null").st_mode)


def test_awkward_names_keep_the_list_in_walking_order(tmp_path):
    """Names that sort differently as strings and as paths, and names with the list's own
    separators in them: the list, the walk and a recorded update agree."""
    folder = tmp_path / "out"
    for name in ("a", "a b", "a-b", "a.b", "a/b", "a/b/c", "a%09", "tab\there", "new\nline", "z"):
        path = folder / name
        if name in ("a", "a/b"):
            path.mkdir(parents=True, exist_ok=True)
        else:
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(name * 3)
    (folder / os.fsdecode(b"caf\xe9")).write_text("latin-1 name")
    write_manifest(folder, "test")
    check_owned(folder, "test")
    with locked(folder):
        with atomic_file(folder / "a" / "added.txt") as temporary:
            temporary.write_text("added")
        (folder / "a-b").unlink()
        from geotiles.outputs import record

        record([folder / "a-b"])
    check_owned(folder, "test")
    entries = [name for name, _ in listed_raw(folder)]
    assert "a/added.txt" in entries and "a-b" not in entries


def listed_raw(folder: Path) -> list[tuple[str, str]]:
    from geotiles.ownership import _Listing, read_manifest

    return list(_Listing(folder, read_manifest(folder)))


def test_a_write_without_the_folders_lock_is_not_recorded(tmp_path):
    """A file that lands in an output without its writer holding the output's lock (a user's
    script, `localise --out DATASET/x.csv`) is not vouched for: --overwrite then refuses."""
    folder = tmp_path / "ds"
    folder.mkdir()
    write_manifest(folder, "geotiles cut")
    with atomic_file(folder / "fixes.csv") as temporary:
        temporary.write_text("id,lon,lat\n")
    with pytest.raises(InputError, match="holds fixes.csv, which geotiles cut did not write"):
        check_owned(folder, "geotiles cut")
    with locked(folder), atomic_file(folder / "fixes.csv") as temporary:
        temporary.write_text("id,lon,lat\n")
    check_owned(folder, "geotiles cut")


def test_a_folder_inside_an_owned_folder_is_checked_in_turn(tmp_path):
    run = tmp_path / "run"
    with owned_folder(run, "pipelines/train_region.py"):
        cut([position_raster(tmp_path / "r.tif", "EPSG:32633", LON0, LAT0, 100, 1.0)], run / "data", OPTIONS)
    assert ("data", "owned") in listed(run)
    assert_list_is_true(run)
    check_owned(run, "pipelines/train_region.py")
    (run / "data" / "notes.txt").write_text("mine\n")
    with pytest.raises(InputError, match=r"holds data/notes\.txt, which geotiles cut did not write"):
        check_owned(run, "pipelines/train_region.py")


def test_a_full_disk_is_named_whichever_way_it_is_reported(tmp_path, monkeypatch):
    import geotiles.failures

    monkeypatch.setattr(geotiles.failures, "_file_size_limit", lambda: None)  # as without ulimit -f
    journal.begin()
    out = check_destination(tmp_path / "out")
    full = "No space left on device"
    cases = [
        (OSError(errno.ENOSPC, full, str(tmp_path / "x.tif")), f"disk full writing {tmp_path / 'x.tif'}"),
        (OSError(errno.ENOSPC, full, str(tmp_path / ".x.k3j.partial.tif")), f"disk full writing {out}"),
        (OSError("1048576 requested and 4096 written"), f"disk full writing {out}"),  # numpy's
        (InputError(None, "File too large"), f"file too large writing {out}"),  # from a worker
    ]
    for error, message in cases:
        assert failure_message(error) == message
    assert failure_message(OSError(errno.ENOENT, "No such file or directory", "x")) == "x: No such file or directory"


# --- what a command says once it has finished, or when the disk is full -------------------------


LAUNCH = """
import os, signal, sys
import geotiles.journal, geotiles.outputs
program, at, signum = sys.argv[1], sys.argv[2], int(sys.argv[3])
hooked = geotiles.journal if at.startswith("published:") else geotiles.outputs
name = "published" if at.startswith("published:") else "write_manifest"
original = getattr(hooked, name)

def signalled(*args, **kwargs):
    result = original(*args, **kwargs)
    if name == "write_manifest" or os.fspath(args[0]) == at.split(":", 1)[1]:
        os.kill(os.getpid(), signum)  # delivered once the renames in progress are done
    return result

setattr(hooked, name, signalled)
# A job started in the background of a shell inherits SIGINT ignored; a user's command has it.
signal.signal(signal.SIGINT, signal.default_int_handler)
sys.argv = [program, *sys.argv[4:]]
from geotiles.cli import main
main()
"""


def _signalled(at: str, signum: int, *args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", LAUNCH, "geotiles", at, str(int(signum)), *args],
                          cwd=cwd, capture_output=True, text=True, timeout=300,
                          env={**os.environ, "PYTHONPATH": str(REPO)})


def test_a_signal_after_the_publish_says_the_output_is_complete(outputs_world, tmp_path):
    shutil.copytree(outputs_world / "ds", tmp_path / "ds")
    ortho = str(outputs_world / "inputs" / "ortho.tif")
    done = _signalled(f"published:{tmp_path / 'ds'}", signal.SIGTERM, "cut", ortho, *CUT_ARGS,
                      "--out", str(tmp_path / "ds"), "--overwrite", cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    assert done.stderr.strip() == f"{tmp_path / 'ds'}: complete (interrupted after it was written; " \
                                  "nothing to run again)"
    assert_list_is_true(tmp_path / "ds")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"]  # the replaced folder is gone too

    single = _signalled(f"published:{tmp_path / 'sat.tif'}", signal.SIGINT, "degrade", ortho,
                        "--out", str(tmp_path / "sat.tif"), "--gsd", "2", "-q", cwd=tmp_path)
    assert single.returncode == 0 and "sat.tif: complete" in single.stderr, single.stderr


def test_a_signal_before_the_publish_is_a_failure_that_leaves_the_old_output(outputs_world, tmp_path):
    shutil.copytree(outputs_world / "ds", tmp_path / "ds")
    before = state(tmp_path)
    stopped = _signalled("write_manifest", signal.SIGTERM, "cut", str(outputs_world / "inputs" / "ortho.tif"),
                         *CUT_ARGS, "--out", str(tmp_path / "ds"), "--overwrite", cwd=tmp_path)
    assert stopped.returncode == 1 and stopped.stderr.strip() == "Aborted!", stopped.stderr
    assert state(tmp_path) == before


def _small_files_only():
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit fails with EFBIG
    _, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
    resource.setrlimit(resource.RLIMIT_FSIZE, (64 * 1024, hard))


def test_a_file_size_limit_is_one_line_naming_the_output(outputs_world, tmp_path):
    out = tmp_path / "ds"
    result = subprocess.run([sys.executable, "-c", "import sys; from geotiles.cli import main; "
                             "sys.argv[0] = 'geotiles'; main()", "cut",
                             str(outputs_world / "inputs" / "ortho.tif"), "--out", str(out), "--tile-px", "256",
                             "--scales", "1", "-q"],
                            cwd=tmp_path, capture_output=True, text=True, timeout=300,
                            env={**os.environ, "PYTHONPATH": str(REPO)}, preexec_fn=_small_files_only)
    lines = result.stderr.strip().splitlines()
    assert result.returncode == 1 and len(lines) == 1, result.stderr
    assert lines[0] == (f"Error: file too large writing {out} (files may hold at most 65,536 bytes "
                        "here: see ulimit -f)")
    assert list(tmp_path.iterdir()) == []


# --- legitimate updates keep the list true ------------------------------------------------------


def _geotiles(*args) -> None:
    result = CliRunner().invoke(geotiles_main, [str(a) for a in args])
    assert result.exit_code == 0, result.output


def test_updates_of_a_dataset_keep_its_list_true_and_it_stays_replaceable(outputs_world, tmp_path):
    ortho = outputs_world / "inputs" / "ortho.tif"
    ds = tmp_path / "ds"
    _geotiles("cut", ortho, "--out", ds, *CUT_ARGS)
    assert_list_is_true(ds)
    for update in (["simulate", ortho, "--out", ds, "--altitudes", "80", "--view-px", "64x48", "-q"],
                   ["fly", ortho, "--out", ds, "--legs", "2", "--leg-length", "60", "--size", "64x48"],
                   ["neighbours", ds, "-k", "3"],
                   ["split", ds, "--test-fraction", "0.3", "--buffer", "20"],
                   ["simulate", ortho, "--out", ds, "--altitudes", "90", "--view-px", "64x48", "-q",
                    "--overwrite"]):
        _geotiles(*update)
        assert_list_is_true(ds)
    assert {name.split("/")[0] for name, _ in listed(ds)} == {"index.gpkg", "satellite", "uav", "flights"}
    _geotiles("cut", ortho, "--out", ds, *CUT_ARGS, "--overwrite")
    assert_list_is_true(ds)
    assert not (ds / "uav").exists() and sorted(p.name for p in tmp_path.iterdir()) == ["ds"]


def test_a_resumed_training_keeps_its_list_true(outputs_world, tmp_path):
    from g2cl.train.trainer import train
    from tests.test_train import tiny_config

    dataset = make_dataset(tmp_path / "grid", splits={0: "test", 1: "test", 2: "buffer", 3: "val", 4: "val"})
    run = tmp_path / "run"
    train(tiny_config(dataset), run, stop_after=1)
    assert_list_is_true(run)
    train(tiny_config(dataset), run, resume=True)
    assert_list_is_true(run)
    assert {"last.pt", "config.yaml", "metrics.csv"} <= {name for name, _ in listed(run)}
    train(tiny_config(dataset, epochs=1), run, overwrite=True)
    assert_list_is_true(run)


@pytest.mark.slow
def test_a_pipeline_rerun_with_overwrite_replaces_its_own_run(tmp_path):
    sample = REPO / "sample" / "banepa_sample.tif"
    args = [sys.executable, str(REPO / "pipelines" / "train_region.py"), str(sample), "--quick",
            "--out", str(tmp_path / "run"), "--image-size", "32", "--device", "cpu", "-q"]
    for extra in (["--epochs", "1"], ["--epochs", "2", "--overwrite"]):
        result = subprocess.run([*args, *extra], capture_output=True, text=True, timeout=600,
                                env={**os.environ, "PYTHONPATH": str(REPO)})
        assert result.returncode == 0, result.stderr
        assert_list_is_true(tmp_path / "run")
    assert {name for name, value in listed(tmp_path / "run") if value == "owned"} == {"data", "train", "eval"}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]


def test_a_file_output_may_replace_its_own_file_inside_a_dataset_never_the_datasets(tmp_path):
    folder = tmp_path / "made"
    folder.mkdir()
    (folder / "index.gpkg").write_bytes(b"the dataset's index")
    (folder / "sub").mkdir()
    (folder / "sub" / "tile.jpg").write_bytes(b"a tile")
    write_manifest(folder, "geotiles cut")  # lists index.gpkg and sub/tile.jpg
    (folder / "fixes.csv").write_text("written later by localise, not on the list\n")
    for ours in ("index.gpkg", "sub/tile.jpg", MANIFEST, LISTING):
        with pytest.raises(InputError, match=r"is part of .*made by geotiles cut"):
            check_destination(folder / ours, folder=False, overwrite=True)
    assert check_destination(folder / "fixes.csv", folder=False, overwrite=True) == folder / "fixes.csv"
    assert check_destination(folder / "sub" / "new.csv", folder=False) == folder / "sub" / "new.csv"
    assert (folder / "index.gpkg").read_bytes() == b"the dataset's index"


def test_only_marked_leftovers_beside_an_output_are_removed(tmp_path):
    """A user's folders named like this project's scratch folders survive a cut and its
    overwrite; a marked staging folder left by a killed run is removed."""
    from geotiles.ownership import SCRATCH_MARK

    raster = tmp_path / "ortho.tif"
    position_raster(raster, "EPSG:32633", LON0, LAT0, extent_m=200, res_m=1.0)
    mine = {tmp_path / ".out.backup12.old" / "thesis.docx": "the thesis\n",
            tmp_path / ".out.v1.partial" / "draft.txt": "a draft\n",
            tmp_path / ".out.abcdefgh.partial" / "plan.txt": "a name like ours, but no mark\n"}
    for path, text in mine.items():
        path.parent.mkdir()
        path.write_text(text)
    killed = tmp_path / ".out.k1l2e3d4.partial"  # as a killed run leaves it: marked
    killed.mkdir()
    (killed / SCRATCH_MARK).touch()
    (killed / "half.jpg").write_bytes(b"half a tile")
    cut([raster], tmp_path / "out", OPTIONS)
    assert not killed.exists()
    cut([raster], tmp_path / "out", OPTIONS, overwrite=True)
    assert {path: path.read_text() for path in mine} == mine
    assert not (tmp_path / "out" / SCRATCH_MARK).exists()
    assert_list_is_true(tmp_path / "out")
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        [".out.backup12.old", ".out.v1.partial", ".out.abcdefgh.partial", "ortho.tif", "out"])


def test_an_edit_that_keeps_a_files_size_blocks_the_overwrite(tmp_path):
    raster = tmp_path / "ortho.tif"
    position_raster(raster, "EPSG:32633", LON0, LAT0, extent_m=200, res_m=1.0)
    cut([raster], tmp_path / "out", OPTIONS)
    tile = next((tmp_path / "out" / "satellite").rglob("*.jpg"))
    edited = bytes(255 - b for b in tile.read_bytes())  # other bytes, the same size
    tile.write_bytes(edited)
    with pytest.raises(InputError, match=r"holds satellite/\S+\.jpg, changed since geotiles cut wrote it"):
        cut([raster], tmp_path / "out", OPTIONS, overwrite=True)
    assert tile.read_bytes() == edited


def test_without_a_key_nothing_is_replaced_and_the_message_says_why(tmp_path, monkeypatch):
    """Where the key can be neither read nor made (its folder under a file), lists carry no
    keyed digest: --overwrite replaces nothing, and says it is for want of a key."""
    import geotiles.vouch as vouch

    monkeypatch.setenv("GEOTILES_G2CL_CONFIG", str(tmp_path / "a-file" / "config"))
    (tmp_path / "a-file").write_text("not a folder")
    monkeypatch.setattr(vouch, "_KEYS", {})
    folder = tmp_path / "out"
    folder.mkdir()
    (folder / "a.txt").write_text("written by the command")
    write_manifest(folder, "geotiles cut")
    assert json.loads((folder / MANIFEST).read_text())["files"]["mac"] is None
    with pytest.raises(InputError, match=r"does not vouch for \(no key to vouch with: .*a-file/config/key "
                                         r"can be neither read nor made\)"):
        check_owned(folder, "geotiles cut")
    assert (folder / "a.txt").read_text() == "written by the command"
