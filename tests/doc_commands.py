"""The commands a page shows, checked against the real command lines (the README's and the docs'
doc check): a `geotiles`/`g2cl` command must name real subcommands and options, a pipeline script
its own options, `python -m benchmarks.NAME` a module that exists."""

from __future__ import annotations

import importlib.util
import re
import shlex
from pathlib import Path

import click

ROOT = Path(__file__).resolve().parents[1]
BASH_BLOCK = re.compile(r"```bash\n(.*?)```", re.S)
INLINE = re.compile(r"`((?:geotiles|g2cl|python pipelines/|python -m benchmarks\.)[^`]*)`")


def shell_lines(text: str) -> list[str]:
    """The command lines of a page's bash blocks, continuation lines joined, comments dropped."""
    lines = []
    for block in BASH_BLOCK.findall(text):
        for line in block.replace("\\\n", " ").splitlines():
            line = line.split(" #", 1)[0].strip()
            if line and not line.startswith("#"):
                lines.append(line)
    return lines


def inline_commands(text: str) -> list[str]:
    """Commands quoted in running text, e.g. `g2cl gallery build --faiss`."""
    return [found.strip() for found in INLINE.findall(text)]


def commands_of(line: str) -> list[list[str]]:
    """The simple commands of one shell line (split at && and ;), as words; a synopsis's
    optional parts (`[--float16]`) and alternatives (`--photos DIR|--frames CSV`) unwrapped."""
    commands = []
    for part in re.split(r"&&|;", line):
        words = [piece for word in shlex.split(part) for piece in word.strip("[]").split("|")]
        if words:
            commands.append(words)
    return commands


def _groups() -> dict[str, click.Group]:
    from g2cl.cli import main as g2cl_main
    from geotiles.cli import main as geotiles_main

    return {"geotiles": geotiles_main, "g2cl": g2cl_main}


def _option_names(command: click.Command) -> set[str]:
    names = {"--help"}
    for param in command.params:
        names.update(getattr(param, "opts", ()))
        names.update(getattr(param, "secondary_opts", ()))
    return names


def check_cli(words: list[str]) -> list[str]:
    """Problems with a `geotiles ...`/`g2cl ...` command: unknown subcommand or option."""
    name = Path(words[0]).name
    command: click.Command = _groups()[name]
    path, rest = [name], words[1:]
    while isinstance(command, click.Group) and rest and not rest[0].startswith("-"):
        with click.Context(command, info_name=" ".join(path)) as ctx:
            sub = command.get_command(ctx, rest[0])
        if sub is None:
            return [f"{' '.join(path)} has no command {rest[0]!r}"]
        command, path, rest = sub, [*path, rest[0]], rest[1:]
    known = _option_names(command)
    return [f"{' '.join(path)} has no option {word.split('=')[0]}" for word in rest
            if word.startswith("--") and word.split("=")[0] not in known]


def _pipeline_parser(script: str):
    spec = importlib.util.spec_from_file_location(f"pipeline_{Path(script).stem}", ROOT / script)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.make_parser()


def check_pipeline(words: list[str]) -> list[str]:
    """Problems with a `python pipelines/SCRIPT ...` command: a missing script or option."""
    script = words[1]
    if not (ROOT / script).is_file():
        return [f"{script} does not exist"]
    known = set(_pipeline_parser(script)._option_string_actions)
    return [f"{script} has no option {word}" for word in words[2:]
            if word.startswith("--") and word.split("=")[0] not in known]


def check_benchmark(words: list[str]) -> list[str]:
    module = words[2]
    if module.split(".", 1)[1].isupper():
        return []  # a placeholder: `python -m benchmarks.NAME`
    path = ROOT / (module.replace(".", "/") + ".py")
    return [] if path.is_file() else [f"{module}: no such benchmark ({path.relative_to(ROOT)})"]


def check_words(words: list[str]) -> list[str]:
    """Problems with one command, [] when it is one this repository runs or does not own."""
    while words and "=" in words[0] and not words[0].startswith("-"):
        words = words[1:]  # VAR=value prefixes
    if not words:
        return []
    program = Path(words[0]).name
    if program in ("geotiles", "g2cl"):
        return check_cli(words)
    if program.startswith("python") and len(words) > 1 and words[1].startswith("pipelines/"):
        return check_pipeline(words)
    if program.startswith("python") and words[1:2] == ["-m"] and words[2].startswith("benchmarks."):
        return check_benchmark(words)
    return []


def check_text(text: str) -> list[str]:
    """Every problem with the commands of a page's bash blocks and running text."""
    problems = []
    for line in [*shell_lines(text), *inline_commands(text)]:
        for words in commands_of(line):
            problems += [f"{line}: {problem}" for problem in check_words(words)]
    return problems
