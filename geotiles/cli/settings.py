"""Click options generated from a settings dataclass (:mod:`geotiles.settings`): the flag, its
type and range, its help and its default come from the field, so a command cannot drift from
the library's defaults or checks."""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Callable, Iterable
from typing import Any

import click

from ..settings import (
    Spec,
    allows_none,
    field_types,
    flag_name,
    help_text,
    is_tuple,
    scalar_type,
    specs,
)
from .options import finite


def _click_type(kind: type, spec: Spec) -> click.ParamType | type:
    if spec.choices is not None:
        return click.Choice([str(choice) for choice in spec.choices])
    if kind is int and spec.low is None and spec.high is None:
        return int  # an IntRange without bounds would print "[x<=None]" in --help
    if kind is int:
        return click.IntRange(None if spec.low is None else int(spec.low),
                              None if spec.high is None else int(spec.high),
                              min_open=spec.low_open, max_open=spec.high_open)
    if kind is float:
        return finite(spec.low, spec.high, min_open=spec.low_open, max_open=spec.high_open)
    return str


def _list_callback(kind: type, spec: Spec) -> Callable:
    """A callback that reads ``a,b,c`` (commas or spaces between the values, or the option
    repeated) into a tuple of ``kind`` values, each in the setting's range, ``spec.count`` of
    them when it says how many."""
    item_type = _click_type(kind, spec)

    def parse(ctx, param, value):
        if value is None or value == ():
            return None
        texts = value if isinstance(value, tuple) else (value,)
        items = [part for text in texts for part in re.split(r"[,\s]+", str(text).strip()) if part]
        if not items:
            raise click.BadParameter("give at least one value, comma-separated", param=param)
        if spec.count is not None and len(items) != spec.count:
            raise click.BadParameter(f"give {spec.count} values, comma-separated, not "
                                     f"{len(items)}", param=param)
        if isinstance(item_type, click.ParamType):
            return tuple(item_type.convert(item, param, ctx) for item in items)
        return tuple(items)

    return parse


def _default(field: dataclasses.Field) -> Any:
    if field.default is not dataclasses.MISSING:
        return field.default
    if field.default_factory is not dataclasses.MISSING:
        return field.default_factory()
    return None


def _shown(value: Any) -> str:
    if isinstance(value, tuple):
        return ",".join(f"{v:g}" if isinstance(v, float) else str(v) for v in value)
    return "none" if value is None else str(value)


def setting_option(cls: type, name: str, *, unset: bool = False, default: Any = None) -> Callable:
    """The click option of one field of ``cls``. ``unset``: the option defaults to None (the
    command fills in the rest from another source, a YAML file say) and its help shows the
    field's default; ``default`` replaces the field's default on this command."""
    field = next(f for f in dataclasses.fields(cls) if f.name == name)
    spec = specs(cls)[name]
    annotation = field_types(cls)[name]
    kind = scalar_type(annotation)
    value = _default(field) if default is None else default
    declarations = [flag_name(name, spec), *spec.aliases, name]
    # click states a number's range and a choice's values itself; a list's are stated here.
    text = help_text(spec, with_range=is_tuple(annotation))
    if unset:
        text += f" [default: {_shown(value)}]"
    if kind is bool:
        base = flag_name(name, spec)
        if not value and not unset:
            return click.option(base, *spec.aliases, name, is_flag=True, help=text)
        flags = f"{base}/--no-{base.removeprefix('--')}"
        return click.option(flags, *spec.aliases, name, default=None if unset else value,
                            show_default=not unset, help=text)
    if is_tuple(annotation):
        given = not unset and value is not None
        return click.option(*declarations, multiple=True, default=(_shown(value),) if given else (),
                            show_default=given,
                            callback=_list_callback(kind, spec),
                            metavar="V[,V...]" if spec.count is None else ",".join("V" * spec.count),
                            help=text)
    show = not unset and value is not None
    if unset or (value is None and allows_none(annotation)):
        return click.option(*declarations, type=_click_type(kind, spec), default=None,
                            help=text)
    return click.option(*declarations, type=_click_type(kind, spec), default=value,
                        show_default=show, help=text)


def setting_options(cls: type, names: Iterable[str] | None = None, *, exclude: Iterable[str] = (),
                    unset: bool = False, defaults: dict | None = None) -> Callable:
    """A decorator adding the options of ``cls``'s fields (``names``, in that order, or every
    field whose :class:`Spec` offers an option, in field order, less ``exclude``)."""
    offered = [n for n, spec in specs(cls).items() if spec.option]
    chosen = [n for n in (offered if names is None else names) if n not in set(exclude)]
    defaults = defaults or {}

    def decorate(command):
        for name in reversed(chosen):
            command = setting_option(cls, name, unset=unset, default=defaults.get(name))(command)
        return command

    return decorate


def pop_settings(cls: type, values: dict) -> dict:
    """The fields of ``cls`` among a command's keyword arguments, removed from ``values``."""
    names = {f.name for f in dataclasses.fields(cls)}
    return {name: values.pop(name) for name in list(values) if name in names}
