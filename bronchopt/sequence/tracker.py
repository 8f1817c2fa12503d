"""Simulated pose trackers (EM sensor or robot kinematics) and their presets, with documented sources.

A tracker reports the scope's *physical* pose expressed in the CT frame through a CT-to-patient
registration, so its error has the parts every EM-navigation paper lists:

    E_k = Trans(b(t_k) + drift_t(t_k)) · T_reg · P_k · exp([j_t, j_w + drift_w(t_k)])

- `T_reg`: the rigid registration error, fixed per sequence: a rotation of `registration_rad` about the
  carina (the pivot) and a translation of `registration_mm`, each scaled by U(0.7, 1.3) and with a
  random axis / direction.
- `drift_t`, `drift_w`: slow drift, linear in time at `drift_mm_per_min` / `drift_rad_per_min` in a random
  direction (translation in the world, rotation in the sensor frame).
- `b(t)`: breathing, `breathing_mm * sin(2 pi f t + phase)` along a direction that is mostly
  cranio-caudal (world z, the NIfTI superior axis; the phantom's trachea runs along -z) with a smaller
  antero-posterior part, `f` drawn from `breathing_hz`.
- `j_t`, `j_w`: white jitter per frame (mm, rad, per-axis standard deviations).
- dropouts: events at `dropout_rate_per_s`, each `dropout_s` long, during which the tracker repeats
  its last reading (as an EM system does when the sensor leaves its field or is disturbed).

`P_k` is the scope's physical pose: the ground truth in the CT frame, moved by the CT-to-body divergence
when the sequence has one (`simulate.py`). All lengths mm, angles rad, poses `T_world_cam` (4, 4).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import torch

from bronchopt.errors import InputError
from bronchopt.geometry.se3 import se3_exp, so3_exp


@dataclass(frozen=True)
class TrackerPreset:
    """Error model of a simulated tracker (module docstring); lengths mm, angles rad, times s."""

    registration_mm: float
    registration_rad: float
    drift_mm_per_min: float
    drift_rad_per_min: float
    breathing_mm: float
    breathing_hz: tuple[float, float]
    jitter_mm: float
    jitter_rad: float
    dropout_rate_per_s: float = 0.0
    dropout_s: float = 0.0

    def to_dict(self) -> dict:
        return asdict(self)


TRACKER_PRESETS: dict[str, TrackerPreset] = {
    # EM-tracked bronchoscope (the default). Soper et al. (IEEE TBME 2010, hybrid EM + image tracking
    # of an ultrathin bronchoscope in vivo): 6.30 mm EM error without breathing compensation, 3.36 mm
    # with it — so a few mm of registration error plus a few mm of breathing. Reichl et al. (MICCAI
    # 2013, EM bronchoscope tracking with smooth output): 4.91 mm with jitter of 2.8-3.7 mm between
    # frames in the hybrid output; the raw sensor's static jitter is sub-millimetre (Franz et al., IEEE
    # TMI 2014, review of EM tracking: ~0.5-1 mm RMS for 5/6-DoF sensors in a clinical field). Breathing
    # moves the central airways by a few mm, mostly cranio-caudally, at 12-18 breaths/min (0.2-0.3 Hz).
    "em": TrackerPreset(registration_mm=3.0, registration_rad=0.035, drift_mm_per_min=1.0,
                        drift_rad_per_min=0.01, breathing_mm=2.5, breathing_hz=(0.2, 0.3),
                        jitter_mm=0.3, jitter_rad=0.004),
    # The same sensor with field disturbances: about one 0.3 s dropout every 4 s.
    "em-dropouts": TrackerPreset(registration_mm=3.0, registration_rad=0.035, drift_mm_per_min=1.0,
                                 drift_rad_per_min=0.01, breathing_mm=2.5, breathing_hz=(0.2, 0.3),
                                 jitter_mm=0.3, jitter_rad=0.004, dropout_rate_per_s=0.25, dropout_s=0.3),
    # Robot kinematics: no jitter to speak of, but the catheter's bending model drifts as it advances
    # and the registration error is the same CT-to-patient one (Soper et al.; Reichl et al. for the
    # registration part). Breathing is not sensed by kinematics, so it is an error as large as for EM.
    "robot": TrackerPreset(registration_mm=3.0, registration_rad=0.035, drift_mm_per_min=4.0,
                           drift_rad_per_min=0.04, breathing_mm=2.5, breathing_hz=(0.2, 0.3),
                           jitter_mm=0.05, jitter_rad=0.001),
    # A perfect tracker (tests, and an upper bound on what the prior alone gives).
    "ideal": TrackerPreset(registration_mm=0.0, registration_rad=0.0, drift_mm_per_min=0.0,
                           drift_rad_per_min=0.0, breathing_mm=0.0, breathing_hz=(0.25, 0.25),
                           jitter_mm=0.0, jitter_rad=0.0),
}
DEFAULT_TRACKER = "em"


def tracker_preset(name: str) -> TrackerPreset:
    if name not in TRACKER_PRESETS:
        raise InputError(f"Unknown tracker preset {name!r}; choose one of {', '.join(TRACKER_PRESETS)}.")
    return TRACKER_PRESETS[name]


def _unit(rng: np.random.Generator) -> np.ndarray:
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def _rotation(omega: np.ndarray) -> np.ndarray:
    return so3_exp(torch.as_tensor(omega, dtype=torch.float64)).numpy()


@dataclass(frozen=True)
class TrackerTrace:
    """A simulated tracker's readings and what made them.

    Attributes:
        poses: (N, 4, 4) float64 tracked T_world_cam per frame (mm).
        dropout: (N,) bool, frames whose reading is a repeat of an earlier one.
        info: the drawn parameters (registration error, breathing frequency and direction, ...).
    """

    poses: np.ndarray
    dropout: np.ndarray
    info: dict


def simulate_tracker(P: np.ndarray, times: np.ndarray, preset: TrackerPreset, pivot: np.ndarray,
                     rng: np.random.Generator) -> TrackerTrace:
    """Tracked poses for the physical poses `P (N, 4, 4)` at `times (N,)` s; `pivot (3,)` mm is the point
    the registration rotation turns about (the carina)."""
    n = len(P)
    times = np.asarray(times, dtype=np.float64)
    reg_angle = preset.registration_rad * rng.uniform(0.7, 1.3)
    reg_shift = preset.registration_mm * rng.uniform(0.7, 1.3) * _unit(rng)
    R_reg = _rotation(reg_angle * _unit(rng))
    T_reg = np.eye(4)
    T_reg[:3, :3] = R_reg
    T_reg[:3, 3] = pivot - R_reg @ pivot + reg_shift
    drift_v = preset.drift_mm_per_min / 60.0 * _unit(rng)
    drift_w = preset.drift_rad_per_min / 60.0 * _unit(rng)
    f = rng.uniform(*preset.breathing_hz)
    phase = rng.uniform(0, 2 * np.pi)
    ap = rng.uniform(-0.35, 0.35, size=2)
    direction = np.array([ap[0], ap[1], 1.0]) / np.linalg.norm([ap[0], ap[1], 1.0])
    jitter = np.concatenate([rng.normal(0, preset.jitter_mm, (n, 3)), rng.normal(0, preset.jitter_rad, (n, 3))], 1)
    jitter[:, 3:] += times[:, None] * drift_w
    right = se3_exp(torch.as_tensor(jitter)).numpy()
    world = np.tile(np.eye(4), (n, 1, 1))
    world[:, :3, 3] = (preset.breathing_mm * np.sin(2 * np.pi * f * times + phase))[:, None] * direction \
        + times[:, None] * drift_v
    E = world @ T_reg @ P @ right

    dropout = np.zeros(n, dtype=bool)
    if preset.dropout_rate_per_s > 0 and n > 1:
        dt = float(np.median(np.diff(times)))
        starts = rng.random(n) < preset.dropout_rate_per_s * dt
        length = max(1, int(round(preset.dropout_s / dt)))
        for k in np.flatnonzero(starts):
            dropout[max(k, 1):k + length] = True
        for k in np.flatnonzero(dropout):
            E[k] = E[k - 1]
    info = {"registration_rad": float(reg_angle), "registration_shift_mm": reg_shift.round(4).tolist(),
            "pivot_mm": np.asarray(pivot).round(4).tolist(), "breathing_hz": float(f),
            "breathing_direction": direction.round(4).tolist(), "drift_mm_per_s": drift_v.round(6).tolist(),
            "dropout_frames": int(dropout.sum())}
    return TrackerTrace(poses=E, dropout=dropout, info=info)
