"""What every settings dataclass shares: building it back from a saved dict (config.json, checkpoints)."""

from __future__ import annotations

from dataclasses import fields
from typing import TypeVar

T = TypeVar("T")


def check_keys(cls: type, d: dict) -> dict:
    """A copy of `d` after checking that every key names a field of the dataclass `cls`.

    Raises:
        ValueError: naming the unknown keys (a config from another version or a typo).
    """
    unknown = set(d) - {f.name for f in fields(cls)}
    if unknown:
        raise ValueError(f"unknown {cls.__name__} key(s): {sorted(unknown)}")
    return dict(d)
