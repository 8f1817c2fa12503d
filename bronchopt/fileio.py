"""Atomic file output: every file is written to a temporary name beside it and renamed into place,
so an interrupted run never leaves a half-written file under the final name."""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from pathlib import Path
from typing import Iterator


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path in the same folder; on success it is renamed to `path`.

    The temporary name keeps the suffixes of `path` (libraries such as nibabel pick the format from
    them); on an exception it is removed and `path` is left untouched.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    suffix = "".join(path.suffixes)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name.split('.')[0]}.", suffix=".tmp" + suffix, dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    os.chmod(tmp_path, 0o666 & ~_umask())
    try:
        yield tmp_path
        os.replace(tmp_path, path)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def ensure_writable_dir(path: str | Path, what: str = "output folder") -> None:
    """Create the folder `path` if needed and check that files can be written in it, before any work.

    Raises:
        InputError: one sentence naming the folder when it is a file or cannot be created or written.
    """
    from bronchopt.errors import InputError

    path = Path(path)
    if path.exists() and not path.is_dir():
        raise InputError(f"{path}: the {what} is a file.")
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe = path / f".write-test-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as e:
        raise InputError(f"{path}: cannot write the {what} ({e.strerror or e}).") from None


def write_text(path: str | Path, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def write_json(path: str | Path, obj) -> None:
    write_text(path, json.dumps(obj, indent=2) + "\n")


def read_json(path: str | Path):
    """Parse a JSON file; a missing, unreadable, truncated or invalid one is an `InputError` naming it."""
    from bronchopt.errors import InputError

    path = Path(path)
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise InputError(f"{path}: no such file.") from None
    except OSError as e:
        raise InputError(f"{path}: cannot read it ({e.strerror or e}).") from None
    except (UnicodeDecodeError, ValueError) as e:
        raise InputError(f"{path}: not valid JSON, truncated or corrupt ({e}).") from None


def read_json_dict(path: str | Path) -> dict | None:
    """The JSON object in `path`, or None when the file is missing, unreadable, not JSON or not an object
    (for state files whose absence or damage only means "start over")."""
    from bronchopt.errors import InputError

    try:
        d = read_json(path)
    except InputError:
        return None
    return d if isinstance(d, dict) else None
