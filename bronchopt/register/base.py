"""What a registration method is, and the registry `bronchopt evaluate --method NAME` looks names up in.

A method is any object with

    register(frame: Frame, case: Case, T_init: np.ndarray (4, 4), camera: Camera) -> RegistrationResult

It sees the frame's RGB image, the case's anatomy (mesh, centerline, SDF from the CT) and the initial
pose; it never sees the ground truth — except an *oracle* method (an upper bound for analysis), which
declares `needs_true_depth = True` and then finds the true depth map in `frame.true_depth`. Methods are registered by name with `register_method`; the
built-in ones are imported lazily, so listing them is cheap. A user's own method can also be named as
`package.module:factory` without registering it.
"""

from __future__ import annotations

import importlib
import math
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Callable, Iterator, Protocol

import numpy as np

from bronchopt.case import Case
from bronchopt.errors import InputError
from bronchopt.geometry.camera import Camera


@dataclass(frozen=True)
class Frame:
    """One bronchoscope frame given to a method.

    Attributes:
        case: name of the case (patient) it belongs to.
        frame_id: its id in the case.
        rgb: (H, W, 3) uint8 image.
        true_depth: (H, W) float32 mm at the true pose, given only to oracle methods; None otherwise.
        fov_mask: (H, W) bool, True inside the scope's field of view when it is known (a calibrated
            `fov_radius_px`: `images.fov_disc`); None: methods detect it from the frame.
    """

    case: str
    frame_id: int
    rgb: np.ndarray
    true_depth: np.ndarray | None = None
    fov_mask: np.ndarray | None = None


@dataclass
class RegistrationResult:
    """A method's answer.

    Attributes:
        pose: (4, 4) float64 estimated T_world_cam (mm).
        trajectory: (N, 4, 4) float64 every pose the method visited, initial first, `pose` last.
        timings: stage name -> seconds spent, for latency reports.
        confidence: 0-1, how strongly the frame's evidence supports `pose` over `T_init` (from the
            verifier); NaN when the method does not judge itself. Low confidence means "keep the prior".
        score: the verifier's score of `pose` (lower is better: the render-and-compare loss against the
            frame's depth, `register/verify.py`); NaN when the method does not judge itself or the
            frame has no evidence. With the evidence gate off it is the best candidate's score, what
            the gate (`VerifierConfig.max_score`) compares.
    """

    pose: np.ndarray
    trajectory: np.ndarray
    timings: dict[str, float] = field(default_factory=dict)
    confidence: float = float("nan")
    score: float = float("nan")


class Timer:
    """Seconds per stage, accumulated: `with timer("render_s"): ...`; `timer.seconds` is the dict for
    `RegistrationResult.timings` (stages given at construction start with those values)."""

    def __init__(self, **initial: float) -> None:
        self.seconds: dict[str, float] = dict(initial)

    @contextmanager
    def __call__(self, stage: str) -> Iterator[None]:
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[stage] = self.seconds.get(stage, 0.0) + time.perf_counter() - t0


class Method(Protocol):
    """A registration method. It may also offer `describe() -> dict` with keys `config` (its resolved
    settings, JSON-serialisable) and `weights` (the weight files it loaded), recorded as provenance."""

    def register(self, frame: Frame, case: Case, T_init: np.ndarray, camera: Camera) -> RegistrationResult: ...


MethodFactory = Callable[[], Method]

# Built-in methods: name -> "module:factory", imported on first use. A `variant` factory is one per
# module, given the method's name (its table of settings is `VARIANTS` there).
_DIFFREND = ("diffrend", "diffrend-best", "diffrend-oracle")
_PIPELINE = ("bronchopt", "bronchopt-no-diffrend", "bronchopt-mlp-diffrend", "bronchopt-mlp", "bronchopt-untuned",
             "bronchopt-untuned-no-diffrend", "bronchopt-untuned-mlp-diffrend", "bronchopt-untuned-mlp",
             "bronchopt-oracle")
_BUILTIN: dict[str, str] = {
    "init": "bronchopt.register.init:InitMethod",
    "offsetnet": "bronchopt.register.offsetnet:offsetnet",
    "track-refiner": "bronchopt.register.tracking:track_refiner",
    **dict.fromkeys(_DIFFREND, "bronchopt.register.diffrend:variant"),
    **dict.fromkeys(_PIPELINE, "bronchopt.register.pipeline:variant"),
}
_REGISTERED: dict[str, MethodFactory] = {}


def register_method(name: str, factory: MethodFactory) -> None:
    """Make `factory()` available as `--method name`."""
    if not name or any(c.isspace() for c in name):
        raise ValueError(f"a method name must be a non-empty word, got {name!r}")
    _REGISTERED[name] = factory


def builtin_methods() -> list[str]:
    """The names of the methods that ship with bronchopt."""
    return sorted(_BUILTIN)


def available_methods() -> list[str]:
    """The built-in names and those added with `register_method`."""
    return sorted(set(_BUILTIN) | set(_REGISTERED))


def _import(spec: str) -> MethodFactory:
    module, _, attr = spec.partition(":")
    try:
        return getattr(importlib.import_module(module), attr)
    except (ImportError, AttributeError) as e:
        raise InputError(f"Cannot load the method {spec!r} ({e}).") from None


def make_method(name: str) -> Method:
    """An instance of the method called `name` (a registered name or `module:factory`)."""
    if name in _REGISTERED:
        return _REGISTERED[name]()
    if name in _BUILTIN:
        spec = _BUILTIN[name]
        return _import(spec)(name) if spec.endswith(":variant") else _import(spec)()
    if ":" in name:
        return _import(name)()
    raise InputError(f"Unknown method {name!r}; available: {', '.join(available_methods())} "
                     "(or give your own as package.module:factory).")


def check_result(result: RegistrationResult, name: str) -> RegistrationResult:
    """Validate what a method returned: a finite proper rigid pose, a trajectory ending at it."""
    pose = np.asarray(result.pose, dtype=np.float64)
    if pose.shape != (4, 4) or not np.isfinite(pose).all():
        raise ValueError(f"method {name!r} returned a pose that is not a finite 4x4 matrix")
    R = pose[:3, :3]
    if np.abs(R.T @ R - np.eye(3)).max() > 1e-4 or abs(np.linalg.det(R) - 1.0) > 1e-4 \
            or np.abs(pose[3] - [0, 0, 0, 1]).max() > 1e-9:
        raise ValueError(f"method {name!r} returned a pose whose rotation is not proper")
    traj = np.asarray(result.trajectory, dtype=np.float64).reshape(-1, 4, 4)
    if len(traj) == 0 or not np.isfinite(traj).all():
        raise ValueError(f"method {name!r} returned an empty or non-finite trajectory")
    confidence = float(result.confidence)
    if not (math.isnan(confidence) or 0.0 <= confidence <= 1.0):
        raise ValueError(f"method {name!r} returned a confidence outside 0-1 ({confidence})")
    return RegistrationResult(pose=pose, trajectory=traj, timings=dict(result.timings), confidence=confidence,
                              score=float(getattr(result, "score", math.nan)))
