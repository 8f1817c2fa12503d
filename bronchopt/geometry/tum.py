"""TUM pose files: one pose per line, `id tx ty tz qx qy qz qw`, `#` comment lines allowed.

Poses are `T_world_cam` (camera-to-world), translation in mm, Hamilton quaternion scalar last
(DESIGN §3) — the layout `evo` and OneSLAM read.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from bronchopt.errors import InputError
from bronchopt.fileio import write_text
from bronchopt.geometry.se3 import make_pose, matrix_to_quat, quat_to_matrix

_FIELDS = "id tx ty tz qx qy qz qw"


def write_tum(
    path: str | Path,
    ids: Sequence[str | int],
    T_world_cam: torch.Tensor | np.ndarray,
    comment: str | None = None,
) -> None:
    """Write poses `T_world_cam (N, 4, 4)` (mm) under `ids` to `path` atomically.

    Translation is written with 6 decimals (1e-6 mm) and the quaternion (qw >= 0) with 9, so
    `read_tum` gives the poses back to within 1e-6. Each line of `comment` becomes a `# ` header line.
    Raises ValueError on mismatched lengths, a wrong shape, or an id that is empty or holds whitespace.
    """
    T = torch.as_tensor(T_world_cam).detach().to(device="cpu", dtype=torch.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise ValueError(f"T_world_cam must have shape (N, 4, 4), got {tuple(T.shape)}")
    if len(ids) != T.shape[0]:
        raise ValueError(f"got {len(ids)} ids for {T.shape[0]} poses")
    names = [str(i) for i in ids]
    for name in names:
        if not name or name.split() != [name] or name.startswith("#"):
            raise ValueError(f"pose id {name!r} must be non-empty, without whitespace, not starting with '#'")
    t = T[:, :3, 3].tolist()
    q = matrix_to_quat(T[:, :3, :3]).tolist()
    lines = [] if comment is None else [f"# {line}".rstrip() for line in comment.splitlines()]
    lines.append(f"# {_FIELDS}")
    for name, (tx, ty, tz), (qx, qy, qz, qw) in zip(names, t, q):
        lines.append(f"{name} {tx:.6f} {ty:.6f} {tz:.6f} {qx:.9f} {qy:.9f} {qz:.9f} {qw:.9f}")
    write_text(path, "\n".join(lines) + "\n")


def read_tum(path: str | Path) -> tuple[list[str], torch.Tensor]:
    """Read a TUM file: `(ids, T_world_cam)` with `T_world_cam (N, 4, 4)` float64, mm.

    Blank lines and lines starting with `#` are skipped; quaternions are normalised. Raises InputError
    (naming the file and line) for a missing or unreadable file, a line without exactly 8 fields, a
    field that is not a finite number, or a zero quaternion.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise InputError(f"Pose file {path} does not exist.") from None
    except (OSError, UnicodeDecodeError) as err:
        raise InputError(f"Pose file {path} cannot be read as text ({err}).") from None

    ids: list[str] = []
    values: list[list[float]] = []
    for lineno, line in enumerate(text.splitlines(), start=1):
        fields = line.split()
        if not fields or fields[0].startswith("#"):
            continue
        where = f"Pose file {path} line {lineno}"
        if len(fields) != 8:
            raise InputError(f"{where} has {len(fields)} fields, expected 8 ({_FIELDS}).")
        try:
            numbers = [float(f) for f in fields[1:]]
        except ValueError:
            raise InputError(f"{where} has a field that is not a number: {line.strip()!r}.") from None
        if not all(math.isfinite(x) for x in numbers):
            raise InputError(f"{where} has a NaN or infinite value: {line.strip()!r}.")
        if math.sqrt(sum(x * x for x in numbers[3:])) < 1e-12:
            raise InputError(f"{where} has a zero quaternion, which is not a rotation.")
        ids.append(fields[0])
        values.append(numbers)

    data = torch.tensor(values, dtype=torch.float64).reshape(-1, 7)
    return ids, make_pose(quat_to_matrix(data[:, 3:]), data[:, :3])
