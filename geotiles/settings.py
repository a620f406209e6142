"""Settings that carry their own help, unit and range: one source for a default, its check and
its command-line option.

A settings dataclass declares each field with :func:`setting`; :func:`check_settings` (called
from the dataclass's ``__post_init__``) refuses a value outside the declared range with an
:class:`~geotiles.errors.InputError` that names the Python argument, and
:func:`geotiles.cli.settings.setting_options` turns the same fields into click options, whose
help text states the unit, the range and the default, and whose range click enforces on the
command line (where the message names the flag).

    @dataclass(frozen=True)
    class Survey:
        spacing_m: float = setting(20.0, "Distance between locations.", unit="m", low=0,
                                   low_open=True)

        def __post_init__(self):
            check_settings(self)

Field names follow one rule: a length in metres ends in ``_m`` (``spacing_m``), an angle in
``_deg``, a size in pixels in ``_px``, a duration in ``_s``; the share of a tile or view that may
be off the data is ``max_invalid``.
"""

from __future__ import annotations

import dataclasses
import math
import os
import typing
from collections.abc import Iterable
from dataclasses import MISSING, dataclass
from typing import Any

from .errors import InputError

META_KEY = "setting"


@dataclass(frozen=True)
class Spec:
    """What a setting is: its help, unit, range (``low``/``high``, open or closed) or choices,
    for a tuple the number of its items (``count``; None: any number), and
    how it appears on a command line (``flag``: the option's own name when it is not
    ``--field-name``; ``aliases``: older names still accepted; ``option``: whether commands
    generated from the dataclass offer it at all)."""

    help: str
    unit: str | None = None
    low: float | None = None
    high: float | None = None
    low_open: bool = False
    high_open: bool = False
    choices: tuple | None = None
    flag: str | None = None
    aliases: tuple[str, ...] = ()
    option: bool = True
    count: int | None = None

    def describe_range(self) -> str:
        """The range in words, e.g. ``> 0``, ``0 to 1``, ``one of jpg, png``; '' when free."""
        if self.choices is not None:
            return "one of " + ", ".join(map(str, self.choices))
        low = None if self.low is None else f"{'>' if self.low_open else '>='} {_number(self.low)}"
        high = None if self.high is None else f"{'<' if self.high_open else '<='} {_number(self.high)}"
        if low and high and not self.low_open and not self.high_open:
            return f"{_number(self.low)} to {_number(self.high)}"
        return " and ".join(part for part in (low, high) if part)

    def admits(self, value: float) -> bool:
        """Whether a number lies in the range."""
        if self.low is not None and not (value > self.low if self.low_open else value >= self.low):
            return False
        if self.high is not None and not (value < self.high if self.high_open
                                          else value <= self.high):
            return False
        return True


def _number(value: float) -> str:
    """A bound as people write it: whole numbers in full (4294967295, not 4.29497e+09)."""
    if float(value).is_integer() and abs(value) < 1e15:
        return str(int(value))
    return f"{value:g}"


def setting(default: Any = MISSING, help: str = "", *, default_factory: Any = MISSING,
            unit: str | None = None, low: float | None = None, high: float | None = None,
            low_open: bool = False, high_open: bool = False, choices: Iterable | None = None,
            count: int | None = None, flag: str | None = None, aliases: tuple[str, ...] = (),
            option: bool = True) -> Any:
    """A dataclass field with its :class:`Spec` in the field's metadata."""
    spec = Spec(help, unit, low, high, low_open, high_open,
                None if choices is None else tuple(choices), flag, tuple(aliases), option, count)
    return dataclasses.field(default=default, default_factory=default_factory,
                             metadata={META_KEY: spec})


def spec_of(field: dataclasses.Field) -> Spec | None:
    """The :class:`Spec` of a field made by :func:`setting`, else None."""
    return field.metadata.get(META_KEY)


def specs(cls: type | Any) -> dict[str, Spec]:
    """Each field of a settings dataclass (or instance) that has a :class:`Spec`, by name."""
    return {f.name: spec_of(f) for f in dataclasses.fields(cls) if spec_of(f) is not None}


def field_types(cls: type | Any) -> dict[str, Any]:
    """The resolved annotation of every field (``from __future__ import annotations`` keeps
    them as strings)."""
    cls = cls if isinstance(cls, type) else type(cls)
    return typing.get_type_hints(cls)


def scalar_type(annotation: Any) -> type:
    """``int``, ``float``, ``str`` or ``bool`` behind ``X | None`` and ``tuple[X, ...]``."""
    if annotation in (int, float, str, bool):
        return annotation
    args = [a for a in typing.get_args(annotation) if a is not type(None) and a is not Ellipsis]
    return scalar_type(args[0]) if args else str


def is_tuple(annotation: Any) -> bool:
    """Whether the annotation is a tuple (or a tuple or None)."""
    origin = typing.get_origin(annotation)
    if origin is tuple:
        return True
    return any(typing.get_origin(a) is tuple for a in typing.get_args(annotation))


def allows_none(annotation: Any) -> bool:
    """Whether the annotation admits None."""
    return type(None) in typing.get_args(annotation)


def check_settings(instance: Any, source: str | os.PathLike | None = None) -> None:
    """Refuse a field of ``instance`` that its :class:`Spec` does not admit: a number that is
    not finite or outside the range, a value outside the choices, a missing value where None is
    not allowed, a tuple with no items (where the field cannot be None either) or not ``count``
    of them. One :class:`InputError` naming ``source`` and the field."""
    types = field_types(instance)
    for name, spec in specs(instance).items():
        value = getattr(instance, name)
        annotation = types[name]
        if value is None:
            if not allows_none(annotation):
                raise InputError(source, f"{name} may not be empty")
            continue
        items = (value,)
        if is_tuple(annotation):
            items = _checked_items(name, value, spec, allows_none(annotation), source)
        for item in items:
            _check_value(name, item, spec, scalar_type(annotation), source)


def _checked_items(name: str, value: Any, spec: Spec, optional: bool, source) -> tuple:
    """The items of a tuple field; one that may be None may also be empty (no values given),
    any other needs at least one value."""
    if not isinstance(value, (tuple, list)):
        raise InputError(source, f"{name} must be a tuple of values, not {value!r}")
    if not value and not optional:
        raise InputError(source, f"{name} may not be empty")
    if spec.count is not None and len(value) != spec.count:
        raise InputError(source, f"{name} must have {spec.count} values, not {len(value)}")
    return tuple(value)


def _check_value(name: str, value, spec: Spec, kind: type, source) -> None:
    if spec.choices is not None:
        if value not in spec.choices:
            raise InputError(source, f"{name} must be {spec.describe_range()}, not {value!r}")
        return
    if kind in (int, float):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise InputError(source, f"{name} must be a number, not {value!r}")
        if not math.isfinite(value):
            raise InputError(source, f"{name} must be a finite number, not {value}")
        if kind is int and value != int(value):
            raise InputError(source, f"{name} must be a whole number, not {value}")
        if not spec.admits(value):
            unit = f" {spec.unit}" if spec.unit else ""
            raise InputError(source, f"{name} must be {spec.describe_range()}{unit}, "
                                     f"not {value:g}")


def help_text(spec: Spec, *, with_range: bool = True) -> str:
    """The option's help: the setting's help, then its unit (and its range) in brackets."""
    parts = [spec.unit, spec.describe_range() if with_range else None]
    extra = ", ".join(part for part in parts if part)
    return f"{spec.help} [{extra}]" if extra else spec.help


def flag_name(name: str, spec: Spec) -> str:
    """The command-line flag of the field ``name``."""
    return spec.flag or "--" + name.replace("_", "-")
