"""The `init` method: returns the initial pose unchanged — the error a navigation system has without
vision-based correction, and the floor every other method must beat."""

from __future__ import annotations

import numpy as np

from bronchopt.case import Case
from bronchopt.geometry.camera import Camera
from bronchopt.register.base import Frame, RegistrationResult


class InitMethod:
    def describe(self) -> dict:
        """Provenance: no settings, no weights."""
        return {"config": {}, "weights": []}

    def register(self, frame: Frame, case: Case, T_init: np.ndarray, camera: Camera) -> RegistrationResult:
        pose = np.array(T_init, dtype=np.float64)
        return RegistrationResult(pose=pose, trajectory=pose[None], timings={})
