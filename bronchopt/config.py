"""What every settings dataclass shares: building it back from a saved dict (config.json, checkpoints).

`from_dict(cls, d)` is the one strict reader of nested frozen dataclasses. It checks, in one place:

- every key names a field (a config from another version, or a typo, is an error);
- every value fits the field's annotation: `bool`, `int` (not a bool), `float` (an int is widened),
  `str`, `Literal[...]` (one of the listed values), `X | None`, `tuple[X, ...]` / `tuple[X, Y]` (a JSON
  list becomes a tuple), `dict`, nested dataclasses (a dict is read recursively); other annotations
  are taken as they are;
- then the class's own `__post_init__` checks run.

Every failure is a `ConfigError` (an `InputError`, so the command line prints its one sentence, and a
`ValueError`) naming the class and the field path, e.g. `PoseNetConfig.warp.grid`.
`check_literals(obj)` gives a `__post_init__` the same `Literal` check for objects built directly.

    from bronchopt.config import from_dict
    cfg = from_dict(PoseNetConfig, json.loads(text))
"""

from __future__ import annotations

import dataclasses
import types
import typing
from typing import Any, Literal, Mapping, TypeVar, Union

from bronchopt.errors import InputError

__all__ = ["ConfigError", "from_dict", "check_literals", "check_keys"]

T = TypeVar("T")


class ConfigError(InputError):
    """A settings dict or value that does not fit its dataclass."""


def _hints(cls: type) -> dict[str, Any]:
    """Field annotations, resolved; a field whose annotation cannot be resolved is taken as `Any`."""
    try:
        return typing.get_type_hints(cls)
    except NameError:
        return {f.name: Any for f in dataclasses.fields(cls)}


def _convert(tp: Any, value: Any, where: str) -> Any:
    """`value` checked against (and, for tuples, floats and dataclasses, converted to) annotation `tp`."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if tp is Any:
        return value
    if origin is Literal:
        if value not in args:
            raise ConfigError(f"{where} must be one of {', '.join(map(repr, args))}, got {value!r}.")
        return value
    if origin in (Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors: list[ConfigError] = []
        for a in (a for a in args if a is not type(None)):
            try:
                return _convert(a, value, where)
            except ConfigError as e:
                errors.append(e)
        raise errors[0] if len(errors) == 1 else ConfigError(f"{where} has the wrong type: {value!r}.")
    if dataclasses.is_dataclass(tp) and isinstance(tp, type):
        if isinstance(value, tp):
            return value
        if not isinstance(value, Mapping):
            raise ConfigError(f"{where} must be a {tp.__name__} settings dict, got {value!r}.")
        return _build(tp, value, where)
    if origin is tuple or tp is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where} must be a list, got {value!r}.")
        if not args:
            return tuple(value)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(args[0], v, f"{where}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(f"{where} must have {len(args)} values, got {len(value)}.")
        return tuple(_convert(a, v, f"{where}[{i}]") for i, (a, v) in enumerate(zip(args, value)))
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where} must be true or false, got {value!r}.")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where} must be an integer, got {value!r}.")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where} must be a number, got {value!r}.")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where} must be a string, got {value!r}.")
        return value
    if origin is dict or tp is dict:
        if not isinstance(value, Mapping):
            raise ConfigError(f"{where} must be a dict, got {value!r}.")
        return dict(value)
    return value


def _build(cls: type[T], d: Mapping, where: str) -> T:
    check_keys(cls, d, where)
    hints = _hints(cls)
    kwargs = {k: _convert(hints[k], v, f"{where}.{k}") for k, v in d.items()}
    try:
        return cls(**kwargs)
    except ConfigError:
        raise
    except (ValueError, TypeError) as e:
        raise ConfigError(f"{where}: {e}".rstrip(".") + ".") from None


def from_dict(cls: type[T], d: Mapping) -> T:
    """The dataclass `cls` built from `d` (missing keys take their defaults), strictly: see the module
    docstring.

    Raises:
        ConfigError: an unknown key, a value of the wrong type or outside its `Literal`, or a value
            the class's own checks refuse.
    """
    if not isinstance(d, Mapping):
        raise ConfigError(f"{cls.__name__} settings must be a dict, got {d!r}.")
    return _build(cls, d, cls.__name__)


def check_literals(obj: Any) -> None:
    """Check every `Literal` field of the dataclass instance `obj` (for its `__post_init__`).

    Raises:
        ConfigError: naming the field and the allowed values.
    """
    hints = _hints(type(obj))
    for f in dataclasses.fields(obj):
        tp = hints[f.name]
        if typing.get_origin(tp) is Literal:
            _convert(tp, getattr(obj, f.name), f"{type(obj).__name__}.{f.name}")


def check_keys(cls: type, d: Mapping, where: str | None = None) -> dict:
    """A copy of `d` after checking that every key names a field of the dataclass `cls` (the key check
    of `from_dict`; kept for `register/`'s configs until they move to `from_dict`).

    Raises:
        ConfigError: naming the unknown keys (a config from another version or a typo).
    """
    unknown = set(d) - {f.name for f in dataclasses.fields(cls)}
    if unknown:
        raise ConfigError(f"unknown {where or cls.__name__} key(s): {sorted(unknown)}")
    return dict(d)
