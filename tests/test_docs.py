"""The documentation site: its CLI reference is every command with the text of its --help, the
site has its four sections, and every page lies in the navigation (MkDocs' strict build in
.ci/run checks the links and the API reference)."""

from __future__ import annotations

import html
import re
from pathlib import Path

import click
import pytest
import yaml
from click.testing import CliRunner

ROOT = Path(__file__).resolve().parents[1]
markdown = pytest.importorskip("markdown")
pytest.importorskip("mkdocs_click")


def every_command() -> list[tuple[click.Group, str, list[str]]]:
    """(top-level group, its name, command path) for every command and group of geotiles and
    g2cl."""
    from g2cl.cli import main as g2cl_main
    from geotiles.cli import main as geotiles_main

    found = []

    def walk(top: click.Group, command: click.Command, path: list[str]) -> None:
        found.append((top, "geotiles" if top is geotiles_main else "g2cl", path))
        if isinstance(command, click.Group):
            with click.Context(command) as ctx:
                for name in command.list_commands(ctx):
                    walk(top, command.get_command(ctx, name), [*path, name])

    walk(geotiles_main, geotiles_main, [])
    walk(g2cl_main, g2cl_main, [])
    return found


@pytest.fixture(scope="module")
def cli_page() -> str:
    """docs/reference/cli.md rendered as MkDocs renders it (the mkdocs-click directive), as text."""
    page = (ROOT / "docs" / "reference" / "cli.md").read_text()
    rendered = markdown.markdown(page, extensions=["mkdocs-click", "fenced_code", "attr_list"])
    return html.unescape(re.sub(r"<[^>]+>", "", rendered))


def test_the_cli_reference_has_every_command_with_its_help(cli_page):
    commands = every_command()
    assert len(commands) >= 17  # 9 geotiles commands, 7 of g2cl with gallery build, 2 groups
    runner = CliRunner()
    flat_page = re.sub(r"\s+", "", cli_page)
    for top, name, path in commands:
        result = runner.invoke(top, [*path, "--help"], prog_name=name)
        assert result.exit_code == 0, path
        help_text = result.output
        usage = help_text.splitlines()[0].replace("Usage: ", "")
        assert usage in cli_page, usage
        options = help_text.split("Options:\n", 1)[1].split("\nCommands:", 1)[0]
        # the whole options block, in order (line breaks differ with the terminal's width, and
        # click breaks after a word's hyphen too, so compare without any white space)
        assert re.sub(r"\s+", "", options) in flat_page, path
        command = top
        for part in path:
            command = command.get_command(click.Context(command), part)
        summary = command.help
        first_words = "".join((summary or "").split()[:6])
        assert first_words in flat_page, path


def test_the_site_has_guides_results_cli_and_api_and_every_page_is_in_it():
    config = yaml.safe_load((ROOT / "mkdocs.yml").read_text())
    nav = config["nav"]
    sections = {next(iter(entry)) for entry in nav if isinstance(entry, dict)}
    assert {"Guides", "Results", "Reference"} <= sections

    def pages(entries) -> list[str]:
        out = []
        for entry in entries:
            value = next(iter(entry.values())) if isinstance(entry, dict) else entry
            out += pages(value) if isinstance(value, list) else [value]
        return out

    listed = set(pages(nav))
    assert {"reference/cli.md", "reference/api/index.md", "tutorials/quickstart.ipynb"} <= listed
    written = {str(p.relative_to(ROOT / "docs")) for p in (ROOT / "docs").rglob("*.md")}
    assert written <= listed, written - listed
    for name in ("dataset", "views", "train", "evaluate", "position", "data-safety", "pipelines", "scale"):
        assert f"guides/{name}.md" in listed
    for name in ("robust", "ablation", "registration", "tracking", "speed"):
        assert f"results/{name}.md" in listed


def test_the_tutorial_page_is_the_tested_notebook_itself():
    nbformat = pytest.importorskip("nbformat")
    page = ROOT / "docs" / "tutorials" / "quickstart.ipynb"
    notebook = ROOT / "notebooks" / "quickstart.ipynb"
    assert page.is_symlink() and page.resolve() == notebook.resolve()  # a link, never a copy
    nbformat.validate(nbformat.read(notebook, as_version=4))  # mkdocs-jupyter needs a valid one
