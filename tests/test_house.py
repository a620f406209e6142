"""The house rules, checked on the source: no import circles (lazy imports inside functions
count too), geotiles never reaches for g2cl or torch, and nothing edits sys.path to find code."""

from __future__ import annotations

import ast
import os
from pathlib import Path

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


TEXT_SUFFIXES = (".py", ".md", ".sh", ".toml", ".cfg", ".ipynb")


def text_files() -> list[Path]:
    """Every text file of the repository (code, documents, scripts, settings, notebooks), outside
    the virtual environment and git's own folder."""
    found = []
    for folder, names, files in os.walk(ROOT):
        names[:] = [name for name in names if name not in (".venv", ".git")]
        found += [Path(folder) / name for name in files if name.endswith(TEXT_SUFFIXES)]
    return sorted(found)


def test_nothing_edits_sys_path():
    """Code is found as installed packages, `python -m` from the repository root, or PYTHONPATH
    in a child's environment; not by editing sys.path, nor by a program text that would, nor by
    a page telling anyone to (the string is not allowed anywhere but here)."""
    files = [path for path in text_files() if path != Path(__file__).resolve()]
    assert ROOT / "benchmarks" / "robust.py" in files and ROOT / "README.md" in files
    assert [path for path in files if "sys" + ".path" in path.read_text(errors="replace")] == []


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
