"""MkDocs hooks: pages that live outside docs/ join the site where they are, never as copies.

- every file of ``benchmarks/results/`` becomes ``results/files/<name>``, its README the index,
  so the results pages link the measurements they quote;
- a line ``--8<-- "README.md:NAME"`` takes a part of the README in (see ``on_page_markdown``);
- lists written as GitHub reads them (right after a paragraph, nested by two spaces) are given
  the blank line and the four spaces Python-Markdown needs (``github_lists``).
"""

from __future__ import annotations

import posixpath
import re
from pathlib import Path

from mkdocs.structure.files import File, Files

ROOT = Path(__file__).resolve().parents[1]
EXTERNAL = {
    "results/files": (ROOT / "benchmarks" / "results", "*"),
}


def on_files(files: Files, config) -> Files:
    for prefix, (folder, pattern) in EXTERNAL.items():
        for path in sorted(folder.glob(pattern)):
            if path.is_file():
                files.append(File.generated(config, f"{prefix}/{path.name}", abs_src_path=str(path)))
    return files


README_LINK = re.compile(r"\]\(docs/([^)\s]+)\)")
README_PART = re.compile(r'^--8<-- "README.md:([\w-]+)"$', re.M)


def readme_part(name: str) -> str:
    """The README's text between its ``[start:NAME]`` and ``[end:NAME]`` markers."""
    found = re.search(rf"<!-- --8<-- \[start:{name}\] -->\n(.*?)<!-- --8<-- \[end:{name}\] -->",
                      (ROOT / "README.md").read_text(), re.S)
    if found is None:
        raise ValueError(f"README.md has no part {name!r} (<!-- --8<-- [start:{name}] --> ... [end:{name}])")
    return found.group(1)


ITEM = re.compile(r"^([-*]|\d+\.) ")
NESTED = re.compile(r"^  (?=\S)")  # a nested item, a table or a paragraph of an item


def github_lists(markdown: str) -> str:
    """The pages and the results files are written for GitHub, whose lists may follow a
    paragraph line directly and nest by two spaces; Python-Markdown needs a blank line before a
    list and four spaces to nest (a table, or a paragraph after a blank line, inside an item
    too). Fenced code is left alone."""
    lines, fenced, previous = [], False, ""
    for line in markdown.split("\n"):
        if line.lstrip().startswith("```"):
            fenced = not fenced
        if not fenced:
            if ITEM.match(line) and previous.strip() and not ITEM.match(previous):
                lines.append("")  # after a paragraph, or after an item's own paragraphs
            line = NESTED.sub("    ", line)
        lines.append(line)
        previous = line
    return "\n".join(lines)


def on_page_markdown(markdown: str, page, config, files) -> str:
    """A line ``--8<-- "README.md:NAME"`` takes that part of the README in, so the front page
    and the site say it once. The README links its pages as ``docs/...`` from the repository
    root: those links are made relative to the page."""
    here = posixpath.dirname(page.file.src_uri) or "."

    def relative(found: re.Match) -> str:
        return f"]({posixpath.relpath(found.group(1), here)})"

    markdown = README_PART.sub(lambda found: README_LINK.sub(relative, readme_part(found.group(1))), markdown)
    return github_lists(markdown)
