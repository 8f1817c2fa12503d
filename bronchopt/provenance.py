"""How a result was made: the code version, the weight files and the data it came from.

Every results folder (`evaluate`, `track`) and every training run records `provenance(...)` so that a
figure can be traced back to the exact code, weights and dataset, and rerun from its folder alone.
"""

from __future__ import annotations

import hashlib
import platform
import subprocess
import sys
from pathlib import Path
from typing import Iterable

from bronchopt import __version__


def sha256_file(path: str | Path, chunk: int = 1 << 20) -> str:
    """Hex sha256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def code_version() -> dict:
    """The package version, the git commit of its source tree (None outside a checkout) and whether
    that tree has uncommitted changes, plus the interpreter and torch versions."""
    import torch

    root = Path(__file__).resolve().parent.parent
    commit, dirty = None, None
    try:
        commit = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True,
                                timeout=5, check=True).stdout.strip() or None
        status = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                                capture_output=True, text=True, timeout=5, check=True).stdout
        dirty = bool(status.strip())
    except (OSError, subprocess.SubprocessError):
        pass
    return {"bronchopt": __version__, "commit": commit, "dirty": dirty, "python": sys.version.split()[0],
            "torch": torch.__version__, "platform": platform.platform()}


def provenance(config: dict | None = None, weights: Iterable[str | Path] = (),
               dataset_json: str | Path | None = None) -> dict:
    """The provenance block written into a results or run folder.

    Args:
        config: the resolved settings of the method or task (JSON-serialisable).
        weights: the weight files it loaded; each is recorded with its sha256.
        dataset_json: the `dataset.json` (or `sequence.json`) of the data it ran on, hashed.
    """
    out = {"code": code_version(), "config": config,
           "weights": {str(p): sha256_file(p) for p in weights}}
    if dataset_json is not None:
        out["dataset"] = {"path": str(dataset_json), "sha256": sha256_file(dataset_json)}
    return out
