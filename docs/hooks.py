"""MkDocs hooks: pages that live outside docs/ join the site where they are, never as copies.

- ``notebooks/quickstart.ipynb`` becomes ``tutorials/quickstart.ipynb`` (rendered by
  mkdocs-jupyter, not executed: the test suite runs it);
- every file of ``benchmarks/results/`` becomes ``results/files/<name>``, its README the index,
  so the results pages link the measurements they quote;
- a line ``--8<-- "README.md:NAME"`` takes a part of the README in (see ``on_page_markdown``).
"""

from __future__ import annotations

import posixpath
import re
from pathlib import Path

from mkdocs.structure.files import File, Files

ROOT = Path(__file__).resolve().parents[1]
EXTERNAL = {
    "tutorials": (ROOT / "notebooks", "*.ipynb"),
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


def on_page_markdown(markdown: str, page, config, files) -> str:
    """A line ``--8<-- "README.md:NAME"`` takes that part of the README in, so the front page
    and the site say it once. The README links its pages as ``docs/...`` from the repository
    root: those links are made relative to the page."""
    here = posixpath.dirname(page.file.src_uri) or "."

    def relative(found: re.Match) -> str:
        return f"]({posixpath.relpath(found.group(1), here)})"

    return README_PART.sub(lambda found: README_LINK.sub(relative, readme_part(found.group(1))), markdown)
