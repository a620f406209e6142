"""One exception type for every fault in the user's input, so the CLI can report it in one line."""

from __future__ import annotations

import os


class InputError(Exception):
    """Bad input: names the offending file (or item) and says what is wrong with it.

    A problem may name the caller's arguments as ``{name}`` placeholders, with ``arguments``
    giving the Python words for each (``{"force": "force=True"}``): the message then reads in
    Python's words, and a command line re-words it in its own with :meth:`worded` (its flags),
    so neither a Python caller is told of flags nor a user of Python arguments.
    """

    def __init__(self, path: str | os.PathLike | None, problem: str, *,
                 arguments: dict[str, str] | None = None):
        self.path = None if path is None else os.fspath(path)
        self.arguments = dict(arguments or {})
        self.template = problem
        self.problem = problem.format(**self.arguments) if self.arguments else problem
        super().__init__(f"{self.path}: {self.problem}" if self.path else self.problem)

    def worded(self, words: dict[str, str]) -> InputError:
        """The same error with its arguments named as ``words`` names them (e.g. a command's
        flags: ``{"force": "--force"}``); arguments ``words`` lacks keep their Python words."""
        if not self.arguments:
            return self
        reworded = {name: words.get(name, python) for name, python in self.arguments.items()}
        return _rebuild(type(self), self.path, self.template.format(**reworded), {})

    def __reduce__(self):
        # Raised in worker processes (cut, simulate --workers N): it must survive pickling.
        return _rebuild, (type(self), self.path, self.template, self.arguments)


def _rebuild(kind: type, path, template: str, arguments: dict) -> InputError:
    error = kind.__new__(kind)
    InputError.__init__(error, path, template, arguments=arguments)
    return error


def literal(text: str) -> str:
    """``text`` safe inside a problem that has ``{name}`` placeholders (braces doubled)."""
    return str(text).replace("{", "{{").replace("}", "}}")


QUOTED = 40  # characters of a value read from a file that a message quotes


def quoted(value: object) -> str:
    """A value read from a file (an id, a cell) as a message quotes it: repr, cut short (the
    file may hold anything)."""
    text = str(value)
    return repr(text if len(text) <= QUOTED else text[:QUOTED] + "...")


def describe_failure(exc: BaseException) -> str | None:
    """One line for an expected failure that did not come as an InputError, else None (a bug).

    The CLIs call this at their boundary, so a failure of the file system, of GDAL or of an image
    decoder reaches the user as a message that names the file, not as a traceback.
    """
    if isinstance(exc, InputError):
        return str(exc)
    if isinstance(exc, MemoryError):
        return "not enough memory for this job (lower the sizes asked for)"
    module = type(exc).__module__.split(".")[0]
    if module in ("rasterio", "pyogrio", "fiona", "PIL"):
        # rasterio's "Read failed. See previous exception" hides GDAL's message, which names
        # the file, in the exception chain.
        messages, cause = [], exc
        while cause is not None and len(messages) < 2:
            text = str(cause)
            if text and "previous exception" not in text:
                messages.append(text)
            cause = cause.__cause__ or cause.__context__
        return _one_line("; ".join(messages) or type(exc).__name__)
    if isinstance(exc, UnicodeError):
        return _one_line(f"text that is not UTF-8 ({exc})")
    if isinstance(exc, OSError):
        where = exc.filename if exc.filename is not None else None
        what = exc.strerror or str(exc) or type(exc).__name__
        return _one_line(f"{where}: {what}" if where else what)
    return None


def _one_line(text: str) -> str:
    return " ".join(text.split())
