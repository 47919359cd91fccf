"""A command's options derived from a settings dataclass, so that each setting's name, type, default
and help are declared once, in the dataclass (model/train_config.py).

Each field becomes an option (or, if named so, an argument) whose help is the field's
`metadata["help"]` followed by its default. The options themselves default to None, so that the
command can tell a setting given on its command line from one left to a config file or checkpoint.
"""

from __future__ import annotations

import dataclasses
import functools
import inspect
import json
import types
import typing
from collections.abc import Callable
from typing import Annotated, Any

import typer


def key_value(text: str, name: str) -> tuple[str, object]:
    """KEY=VALUE with a JSON value (16, [256, 128, 64], true) or else a plain string (max)."""
    key, sep, value = text.partition("=")
    if not sep or not key:
        raise typer.BadParameter(f"{name}: must be KEY=VALUE, got {text!r}")
    try:
        return key, json.loads(value)
    except json.JSONDecodeError:
        return key, value


def _base(hint: Any) -> Any:
    """int for `int | None`; the hint itself otherwise."""
    if typing.get_origin(hint) in (types.UnionType, typing.Union):
        (base,) = [a for a in typing.get_args(hint) if a is not type(None)]
        return base
    return hint


def _is_dict(base: Any) -> bool:
    return base is dict or typing.get_origin(base) is dict


def _annotation(f: dataclasses.Field, hint: Any, positional: bool) -> Any:
    """The typer annotation of one field: the type a command line can give, and its help."""
    base, flag = _base(hint), f.name.replace("_", "-")
    help = f.metadata["help"].removesuffix(".")
    if _is_dict(base):
        help += ", as KEY=VALUE (repeat the flag)"
    if f.default is not None and f.default is not dataclasses.MISSING:
        shown = json.dumps(f.default) if isinstance(f.default, bool) else f.default  # true, as in TOML
        help += f" (default: {shown})"
    help += "."
    if positional:
        return Annotated[base | None, typer.Argument(help=help)]
    if _is_dict(base):
        return Annotated[list[str] | None, typer.Option(help=help, metavar="KEY=VALUE")]
    if base is bool:
        return Annotated[bool | None, typer.Option(f"--{flag}/--no-{flag}", help=help)]
    return Annotated[base | None, typer.Option(help=help)]


def _given(f: dataclasses.Field, hint: Any, value: Any) -> Any:
    """A value from the command line as the field takes it; None when the command line left it out."""
    if value is None or value == []:
        return None
    if _is_dict(_base(hint)):
        return dict(key_value(text, f.name) for text in value)
    return value


def settings_options(cls: type, *, positional: tuple[str, ...] = ()) -> Callable[[Callable], Callable]:
    """Give a command `def command(own options..., **given)` an option for every field of the dataclass
    cls (an argument for the fields named in `positional`); `given` holds the settings set on the
    command line, ready for cls(**given)."""
    hints = typing.get_type_hints(cls)
    fields = dataclasses.fields(cls)

    def decorate(command: Callable) -> Callable:
        own = [
            p
            for p in inspect.signature(command, eval_str=True).parameters.values()
            if p.kind is not p.VAR_KEYWORD
        ]
        clash = {p.name for p in own} & {f.name for f in fields}
        if clash:
            raise TypeError(f"{command.__name__}: its own options {sorted(clash)} are also settings")
        derived = [
            inspect.Parameter(
                f.name,
                inspect.Parameter.KEYWORD_ONLY,
                default=None,
                annotation=_annotation(f, hints[f.name], f.name in positional),
            )
            for f in fields
        ]

        @functools.wraps(command)
        def wrapper(**values: Any) -> Any:
            given = {f.name: _given(f, hints[f.name], values.pop(f.name)) for f in fields}
            return command(**values, **{k: v for k, v in given.items() if v is not None})

        parameters = [*own, *derived]
        wrapper.__signature__ = inspect.Signature(parameters)  # type: ignore[attr-defined]
        wrapper.__annotations__ = {p.name: p.annotation for p in parameters}
        return wrapper

    return decorate
