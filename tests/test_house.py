"""The house rules, checked on the source: no import circles (lazy imports inside functions
count too), geotiles never reaches for g2cl or torch, nothing edits sys.path to find code, and
the benchmarks are a package of small modules with one region catalogue, each a command that
imports quietly, and an index of their results."""

from __future__ import annotations

import ast
import fnmatch
import os
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("geotiles", "g2cl")


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(path: Path, package: str) -> set[str]:
    """Every module named by an import anywhere in the file (module level or in a function)."""
    named = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            named |= {target, *(f"{target}.{alias.name}" for alias in node.names)}
        elif isinstance(node, ast.Import):
            named |= {alias.name for alias in node.names}
    return named


def import_graph() -> dict[str, set[str]]:
    files = {_module_name(f): f for package in PACKAGES for f in (ROOT / package).rglob("*.py")}
    graph = {}
    for name, path in files.items():
        package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
        graph[name] = {m for m in _imports(path, package) if m in files and m != name}
    return graph


def circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan)."""
    index, low, stack, on_stack, found = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for v in graph:
        if v not in index:
            visit(v)
    return found


def test_the_circle_finder_finds_a_circle():
    assert circles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert circles({"a": {"b"}, "b": set()}) == []


def test_no_import_circles():
    assert circles(import_graph()) == []


def test_geotiles_needs_neither_g2cl_nor_torch():
    for path in (ROOT / "geotiles").rglob("*.py"):
        reached = {name.split(".")[0] for name in _imports(path, "geotiles")}
        assert not reached & {"g2cl", "torch", "torchvision", "timm"}, path


_IGNORE_PATTERNS = [line.strip() for line in (ROOT / ".gitignore").read_text().splitlines()
                    if line.strip() and not line.lstrip().startswith(("#", "!"))]


def _ignored(path: Path) -> bool:
    """Whether git would leave ``path`` out: a pattern of the repository's .gitignore, its own
    folder, or a folder a tool keeps for itself (a .gitignore of ``*`` inside, as caches have)."""
    if path.name == ".git" or (path.is_dir() and (path / ".gitignore").is_file()
                               and "*" in (path / ".gitignore").read_text().split()):
        return True
    relative = path.relative_to(ROOT).as_posix()
    for pattern in _IGNORE_PATTERNS:
        pattern = pattern.rstrip("/")
        if pattern.startswith("/") and relative == pattern[1:]:
            return True
        if "/" in pattern.strip("/") and relative == pattern.strip("/"):
            return True
        if "/" not in pattern and fnmatch.fnmatch(path.name, pattern):
            return True
    return False


def text_files() -> list[Path]:
    """Every text file git would see in the repository (code, documents, scripts, settings,
    results, notebooks): not ignored, and without a NUL byte in its first 8 KB (images, models
    and rasters have one)."""
    found = []
    for folder, names, files in os.walk(ROOT):
        names[:] = [name for name in names if not _ignored(Path(folder) / name)]
        for name in files:
            path = Path(folder) / name
            if not _ignored(path):
                with open(path, "rb") as stream:
                    if b"\0" not in stream.read(8192):
                        found.append(path)
    return sorted(found)


def test_the_text_files_are_what_git_would_see():
    files = set(text_files())
    assert {ROOT / "README.md", ROOT / ".ci" / "run", ROOT / "benchmarks" / "robust.py",
            ROOT / "benchmarks" / "results" / "robust.csv"} <= files
    assert not [path for path in files if {".venv", ".git", "__pycache__", ".pytest_cache",
                                           "_work"} & set(path.relative_to(ROOT).parts)]
    assert ROOT / "sample" / "banepa_sample.tif" not in files  # binary


def test_nothing_edits_sys_path():
    """Code is found as installed packages, `python -m` from the repository root, or PYTHONPATH
    in a child's environment; not by editing sys.path, nor by a program text that would, nor by
    a page telling anyone to (the string is not allowed anywhere but here)."""
    files = [path for path in text_files() if path != Path(__file__).resolve()]
    assert [path for path in files if "sys" + ".path" in path.read_text(errors="replace")] == []


BENCHMARKS = ROOT / "benchmarks"
MAX_BENCHMARK_LINES = 500


def test_benchmark_modules_are_at_most_500_lines():
    too_long = [f"{path.relative_to(ROOT)}: {length} lines" for path in sorted(BENCHMARKS.rglob("*.py"))
                if (length := len(path.read_text().splitlines())) > MAX_BENCHMARK_LINES]
    assert too_long == []


def region_definitions(source: str) -> list[str]:
    """The region names ``source`` defines: the ``name`` of each ``Region(...)`` it builds, of each
    ``replace(..., name=...)``, and the first argument (or ``name``) of each call of a function
    it defines to return a Region."""
    tree = ast.parse(source)
    makers = {"Region"} | {node.name for node in ast.walk(tree)
                           if isinstance(node, ast.FunctionDef) and isinstance(node.returns, ast.Name)
                           and node.returns.id == "Region"}
    names = []
    for node in ast.walk(tree):
        if not isinstance(node, ast.Call):
            continue
        called = node.func.id if isinstance(node.func, ast.Name) else getattr(node.func, "attr", "")
        if called not in makers and called != "replace":
            continue
        given = [keyword.value for keyword in node.keywords if keyword.arg == "name"]
        if called in makers and node.args:
            given.append(node.args[0])
        names += [g.value for g in given if isinstance(g, ast.Constant) and isinstance(g.value, str)]
    return names


def test_the_region_finder_finds_every_way_of_defining_one():
    source = ("from dataclasses import replace\n"
              "A = Region(name='a', kind='k', ortho='o', satellite=(), nodata=None)\n"
              "EXTRA = {'b': replace(REGIONS['a'], name='b', kind='same source')}\n"
              "def _look_region(name: str, look) -> Region:\n"
              "    return Region(name=name, kind='', ortho='', satellite=(), nodata=0.0)\n"
              "C = [_look_region('c', None), region_model('not-a-definition')]\n")
    assert sorted(region_definitions(source)) == ["a", "b", "c"]


def test_every_region_is_defined_once_in_the_catalogue():
    defined = {path.name: region_definitions(path.read_text()) for path in sorted(BENCHMARKS.glob("*.py"))}
    elsewhere = {name: found for name, found in defined.items() if found and name != "regions.py"}
    assert elsewhere == {}
    catalogue = defined["regions.py"]
    assert len(catalogue) == len(set(catalogue)) and {"banepa-xp", "banepa-ss", "brighton",
                                                      "banepa-ux", "banepa-rx"} <= set(catalogue)


def shared_data_paths(source: str) -> list[int]:
    """Lines of ``source`` that build a path to the shared data folder: ``X / "shared" / "data"``,
    a path string naming ``shared/data`` joined with ``/`` or passed to ``Path``/``join``, or
    ``"shared", "data"`` side by side in such a call. Words in strings (help, messages,
    docstrings) are not paths."""

    def last(node):
        return last(node.right) if isinstance(node, ast.BinOp) and isinstance(node.op, ast.Div) else node

    def text(node) -> str | None:
        return node.value if isinstance(node, ast.Constant) and isinstance(node.value, str) else None

    lines = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.BinOp) and isinstance(node.op, ast.Div):
            parts = [text(last(node.left)), text(node.right)]
            if parts == ["shared", "data"] or any("shared/data" in (part or "") for part in parts):
                lines.append(node.lineno)
        elif isinstance(node, ast.Call):
            called = node.func.id if isinstance(node.func, ast.Name) else getattr(node.func, "attr", "")
            parts = [text(arg) for arg in node.args]
            if called in ("Path", "PurePath", "join") and (
                    any("shared/data" in (part or "") for part in parts)
                    or any(pair == ("shared", "data") for pair in zip(parts, parts[1:]))):
                lines.append(node.lineno)
    return sorted(set(lines))


def test_the_shared_data_finder_finds_paths_not_words():
    source = ('"""Reads ../shared/data when it is there."""\n'
              'A = Path(__file__).resolve().parents[1].parent / "shared" / "data"\n'
              'B = ROOT / "../shared/data/brighton_uav/x.tif"\n'
              'C = os.path.join(ROOT, "..", "shared", "data")\n'
              'D = Path("../shared/data")\n'
              'parser.add_argument("--data", help="the ../shared/data folder")\n'
              'E = SHARED_DATA / "brighton_uav"\n')
    assert shared_data_paths(source) == [2, 3, 4, 5]


def test_the_shared_data_folder_is_found_in_one_place():
    catalogue = BENCHMARKS / "regions.py"
    assert shared_data_paths(catalogue.read_text())  # the one place
    found = {str(path.relative_to(ROOT)): lines for path in text_files()
             if path.suffix == ".py" and path != catalogue
             and (lines := shared_data_paths(path.read_text()))}
    assert found == {}


def benchmark_scripts() -> list[str]:
    """The modules of benchmarks/ that are commands (``python -m benchmarks.NAME``)."""
    return sorted(path.stem for path in BENCHMARKS.glob("*.py")
                  if 'if __name__ == "__main__":' in path.read_text())


def _tree(folder: Path) -> dict[str, int]:
    return {str(path.relative_to(folder)): path.stat().st_mtime_ns for path in folder.rglob("*")
            if path.is_file() and "__pycache__" not in path.parts}


@pytest.mark.slow
def test_every_benchmark_imports_quietly_and_answers_help():
    import subprocess
    import sys
    from concurrent.futures import ThreadPoolExecutor

    scripts = benchmark_scripts()
    assert {"ablation", "bench_cut", "bench_track", "robust"} <= set(scripts) and len(scripts) >= 14
    before = _tree(BENCHMARKS)
    # Imported in a fresh process (this one may hold some already): no output, no file written.
    imports = "import importlib\n" + "".join(f"importlib.import_module('benchmarks.{name}')\n"
                                              for name in scripts)
    imported = subprocess.run([sys.executable, "-c", imports], cwd=ROOT, capture_output=True,
                              text=True, timeout=300)
    assert (imported.returncode, imported.stdout, imported.stderr) == (0, "", "")

    def help_of(name: str) -> tuple[str, int, str]:
        done = subprocess.run([sys.executable, "-m", f"benchmarks.{name}", "--help"], cwd=ROOT,
                              capture_output=True, text=True, timeout=300)
        return name, done.returncode, done.stdout

    with ThreadPoolExecutor(max_workers=2) as pool:
        answers = list(pool.map(help_of, scripts))
    assert [(name, code) for name, code, _ in answers if code != 0] == []
    assert all(text.startswith("usage:") for _, _, text in answers)
    assert _tree(BENCHMARKS) == before


def test_the_results_index_links_every_results_file():
    results = BENCHMARKS / "results"
    index = (results / "README.md").read_text()
    linked = set(re.findall(r"\]\(([^)#\s]+)\)", index))
    files = {path.name for path in results.iterdir() if path.is_file() and path.name != "README.md"}
    assert sorted(files - linked) == []
    assert sorted(name for name in linked if not (results / name).is_file()) == []


# g2cl's rooms, lowest first: a module may import from its own room and the rooms before it,
# never from a later one (the package's __init__ only names its public API, lazily).
LAYERS = ("model", "search", "train", "position", "evaluation", "deploy", "pipeline", "cli")
MAX_MODULE_LINES = 400
MAX_FUNCTION_LINES = 60


def _room(module: str) -> str | None:
    parts = module.split(".")
    return parts[1] if parts[0] == "g2cl" and len(parts) > 1 else None


def test_the_layer_checker_finds_an_upward_import():
    graph = {"g2cl.model.card": {"g2cl.search.map"}, "g2cl.search.map": {"g2cl.model.card"}}
    assert upward_imports(graph) == [("g2cl.model.card", "g2cl.search.map")]


def upward_imports(graph: dict[str, set[str]]) -> list[tuple[str, str]]:
    found = []
    for module, targets in sorted(graph.items()):
        if _room(module) in LAYERS:
            found += [(module, target) for target in sorted(targets)
                      if _room(target) in LAYERS
                      and LAYERS.index(_room(target)) > LAYERS.index(_room(module))]
    return found


def test_g2cl_has_its_rooms_in_order_and_no_upward_imports():
    top = sorted(p.name for p in (ROOT / "g2cl").iterdir()
                 if p.name != "__init__.py" and (p.suffix == ".py" or (p / "__init__.py").is_file()))
    assert top == sorted(LAYERS), top  # every room is a layer, at most 8 at the top
    assert upward_imports(import_graph()) == []


def test_modules_and_functions_are_small():
    too_long = []
    for folder in ("geotiles", "g2cl", "pipelines"):
        for path in sorted((ROOT / folder).rglob("*.py")):
            text = path.read_text()
            if len(text.splitlines()) > MAX_MODULE_LINES:
                too_long.append(f"{path.relative_to(ROOT)}: {len(text.splitlines())} lines")
            for node in ast.walk(ast.parse(text)):
                if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                    length = node.end_lineno - node.lineno + 1
                    if length > MAX_FUNCTION_LINES:
                        too_long.append(f"{path.relative_to(ROOT)}:{node.lineno} {node.name}: "
                                        f"{length} lines")
    assert too_long == []


BLOCK_TORCH = """
import sys
class Block:
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in ("torch", "torchvision", "timm"):
            raise ImportError(f"{name} is blocked in this process")
sys.meta_path.insert(0, Block())
sys.argv = ["g2cl", *sys.argv[1:]]
from g2cl.cli import main
try:
    main()
finally:
    print("torch imported:", "torch" in sys.modules, file=sys.stderr)
"""


def run_without_torch(*args: str):
    """`g2cl ARGS` in a process where importing torch, torchvision or timm fails."""
    import subprocess
    import sys

    return subprocess.run([sys.executable, "-c", BLOCK_TORCH, *args], capture_output=True,
                          text=True, timeout=300)


def unannotated(source: str) -> list[str]:
    """``line name [parameters lacking annotations] return?`` of each public function or method of
    ``source`` (and ``__init__``/``__call__``; methods of public classes) that lacks a parameter
    annotation (self/cls aside) or a return annotation (``__init__`` aside)."""
    missing = []

    def visit(body, prefix="", in_class=False):
        for node in body:
            if isinstance(node, ast.ClassDef) and not node.name.startswith("_"):
                visit(node.body, prefix + node.name + ".", True)
            elif isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                if node.name.startswith("_") and node.name not in ("__init__", "__call__"):
                    continue
                args = node.args.posonlyargs + node.args.args + node.args.kwonlyargs
                if in_class and args and args[0].arg in ("self", "cls"):
                    args = args[1:]
                lacking = [a.arg for a in args if a.annotation is None]
                if node.args.vararg and node.args.vararg.annotation is None:
                    lacking.append("*" + node.args.vararg.arg)
                if node.args.kwarg and node.args.kwarg.annotation is None:
                    lacking.append("**" + node.args.kwarg.arg)
                no_return = node.returns is None and node.name != "__init__"
                if lacking or no_return:
                    missing.append(f"{node.lineno} {prefix}{node.name} {lacking}"
                                   f"{' return' if no_return else ''}")

    visit(ast.parse(source).body)
    return missing


def test_the_annotation_checker_finds_what_lacks_annotations():
    source = ("def f(a, b: int) -> None: ...\n"
              "def g(a: int): ...\n"
              "def _private(a): ...\n"
              "class C:\n"
              "    def __init__(self, x): ...\n"
              "    def m(self, *args: int, **kwargs) -> int: ...\n"
              "    @classmethod\n"
              "    def of(cls) -> C: ...\n"
              "    def _helper(self, x): ...\n"
              "class _Hidden:\n"
              "    def m(self, x): ...\n")
    assert unannotated(source) == ["1 f ['a']", "2 g [] return", "5 C.__init__ ['x']",
                                   "6 C.m ['**kwargs']"]


def test_public_functions_are_annotated():
    missing = [f"{path.relative_to(ROOT)}:{line}" for package in PACKAGES
               for path in sorted((ROOT / package).rglob("*.py"))
               for line in unannotated(path.read_text())]
    assert missing == []
