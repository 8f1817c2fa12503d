"""`diffrend-best` with another depth network and evidence gate, for choosing a depth network on phantoms.

    BRONCHOPT_DEPTH_NET=PATH BRONCHOPT_MAX_SCORE=0.005 PYTHONPATH=benchmarks \
        .venv/bin/bronchopt evaluate DATASET --method depth_candidate:diffrend_best --out RESULTS

`BRONCHOPT_DEPTH_NET`: a `depth_net.pt` (default: the shipped one); `BRONCHOPT_MAX_SCORE`: the
verifier's `max_score` (default: `VerifierConfig`'s). Everything else is the shipped `diffrend-best`.
"""

from __future__ import annotations

import os

from bronchopt.models.depth_net import load_depth_estimator
from bronchopt.register.diffrend import VARIANTS, DiffRendMethod
from bronchopt.register.verify import VerifierConfig


def diffrend_best() -> DiffRendMethod:
    """The method the environment describes (see the module docstring)."""
    path = os.environ.get("BRONCHOPT_DEPTH_NET") or None
    gate = os.environ.get("BRONCHOPT_MAX_SCORE")
    verifier = VerifierConfig() if gate is None else VerifierConfig(max_score=float(gate))
    return DiffRendMethod(**VARIANTS["diffrend-best"], estimator=load_depth_estimator(path), verifier=verifier)
