"""A depth estimate made as poor as on real anatomy, on phantoms (issue 10, session 4).

On the phantom sequences the shipped network's estimate is close to the truth (SI ~0.005,
`bench_track_depth.py`), on real anatomy it is not (ATM_001 benchmark frames: SI 0.061 against ~0.02 on
phantom benchmarks), and tracking settings chosen on the clean phantoms did not carry over (session 3:
the rotation mean got worse than the tracker on ATM_001). `NoisyDepth` wraps an estimator and
multiplies its output by `exp(n)`, with `n` a smooth random log-depth field of a set variance (its SI
against the clean estimate), correlated in time: successive calls (successive registered frames) see
nearly the same error, as a network that misreads one stretch of airway misreads it in every frame.
This biases what the frames measure, which is what averaging cannot remove.

    n_k = normalise(upsample(G_k)),   G_k = a G_{k-1} + sqrt(1 - a^2) E_k,   a = exp(-1 / corr_calls)

`G`: a (grid, grid) field of standard normals, `E_k` fresh ones, bilinear upsampling to the frame,
then shifted to zero mean and scaled to variance `si` over the pixels. Seeded, deterministic per call
order. Benchmarks only: no method in the package uses it.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from bronchopt.images import resize_map


class NoisyDepth:
    """`DepthEstimator` protocol: `rgb (B, 3, H, W) -> (B, H, W)`, the wrapped estimate times `exp(n)`.

    Args:
        estimator: the clean estimator.
        si: variance of the log-depth noise over the pixels (its SI; 0 returns the clean estimate).
        seed: of the noise fields.
        grid: the noise field's resolution before upsampling (smoothness).
        corr_calls: its correlation length in calls (registered frames).
    """

    def __init__(self, estimator, si: float, seed: int = 0, grid: int = 6, corr_calls: float = 30.0) -> None:
        self.estimator, self.si, self.grid = estimator, float(si), int(grid)
        self.a = math.exp(-1.0 / corr_calls)
        self.rng = np.random.default_rng(seed)
        self.field: np.ndarray | None = None

    def _next_field(self) -> np.ndarray:
        fresh = self.rng.standard_normal((self.grid, self.grid))
        self.field = fresh if self.field is None else self.a * self.field + math.sqrt(1 - self.a ** 2) * fresh
        return self.field

    def __call__(self, rgb: torch.Tensor) -> torch.Tensor:
        d = self.estimator(rgb)
        if self.si <= 0:
            return d
        H, W = d.shape[-2:]
        fields = torch.as_tensor(np.stack([self._next_field() for _ in range(d.shape[0])]), dtype=torch.float32)
        n = resize_map(fields, (H, W))
        n = n - n.mean(dim=(-2, -1), keepdim=True)
        n = n * math.sqrt(self.si) / n.pow(2).mean(dim=(-2, -1), keepdim=True).sqrt().clamp_min(1e-12)
        return d * torch.exp(n.to(d.dtype))
