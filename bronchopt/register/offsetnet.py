"""The OffsetNet baseline as a registration method for `bronchopt evaluate` (DESIGN §5 "Baselines").

Per frame: render the view at the initial pose with the case's mesh at the network's side `S`
(Embree ray cast at `camera.resized(S, S)`: the depth for a `view="depth"` network, the synthetic
bronchoscope RGB of `render.appearance.Shader` for a `view="rgb"` one), resize the frame as in
training (`models.depth_net.resize_frame`), and apply the regressed offset once:

    pose = T_init exp(delta),   trajectory = [T_init, pose]

The rendered depth is point-sampled at `S x S` rather than area-averaged from the full resolution as
in training (`resize_depth`): the same up to resampling, and far fewer rays. An RGB view is shaded
with the default `AppearanceConfig`, which need not be the training data's texture.

Each instance keeps per-case state (the Embree scene, and the shader for an RGB view) keyed by the
case folder, and loads the shipped network (`load_offsetnet()`) on its first frame unless given one.
`RegistrationResult.timings`: `setup_s` (loading the network and building the case's scene; first
frame of a case only), `render_s` (the view at `T_init`) and `net_s` (resizing the frame and the
network).
"""

from __future__ import annotations

import time

import numpy as np
import torch

from bronchopt.case import Case
from bronchopt.geometry.camera import Camera
from bronchopt.models.offsetnet import OffsetNet, load_offsetnet
from bronchopt.register.base import Frame, RegistrationResult
from bronchopt.render.appearance import Shader
from bronchopt.render.raycast import Raycaster
from bronchopt.images import resize_frame
from bronchopt.models.offsetnet import DEFAULT_SIZE

__all__ = ["OffsetNetMethod", "offsetnet"]


class OffsetNetMethod:
    """Registration by one OffsetNet prediction from the initial pose (CPU, no gradient).

    Args:
        net: the network; None loads the shipped weights on first use.
        size: side in px the network works at; None = the `size` its checkpoint records, else
            `DEFAULT_SIZE` (128).
    """

    def __init__(self, net: OffsetNet | None = None, size: int | None = None) -> None:
        self._net = None if net is None else net.eval()
        self._size = size
        self._scenes: dict[str, tuple[Raycaster, Shader | None]] = {}

    def _setup(self, case: Case) -> tuple[OffsetNet, int, Raycaster, Shader | None, float]:
        t0 = time.perf_counter()
        if self._net is None:
            self._net = load_offsetnet()
        if self._size is None:
            self._size = int(getattr(self._net, "meta", {}).get("size", DEFAULT_SIZE))
        key = str(case.root)
        if key not in self._scenes:
            # Non-robust traversal is faster; the rare ray slipping through a shared edge (see
            # register/diffrend.py) is one pixel of the network's input.
            raycaster = Raycaster.from_mesh(case.mesh, robust=False)
            shader = Shader(raycaster) if self._net.config.view == "rgb" else None
            self._scenes[key] = (raycaster, shader)
        return self._net, self._size, *self._scenes[key], time.perf_counter() - t0

    def render_view(self, case: Case, T_init: np.ndarray, camera: Camera) -> torch.Tensor:
        """The network's second input at `T_init`: depth (1, S, S) mm, or RGB (1, 3, S, S) in [0, 1]."""
        net, size, raycaster, shader, _ = self._setup(case)
        cam = camera.resized(size, size)
        hits = raycaster.cast(T_init, cam)
        if shader is None:
            return hits.depth
        return shader(hits, torch.tensor(np.asarray(T_init, dtype=np.float64)), cam)

    def register(self, frame: Frame, case: Case, T_init: np.ndarray, camera: Camera) -> RegistrationResult:
        net, size, _, _, setup_s = self._setup(case)
        T_init_t = torch.tensor(np.asarray(T_init, dtype=np.float64))[None]
        t0 = time.perf_counter()
        view = self.render_view(case, T_init, camera)
        t1 = time.perf_counter()
        rgb = resize_frame(frame.rgb, size)[None].float() / 255.0
        with torch.no_grad():
            pose = net(rgb, view, T_init_t).pose[0].numpy()
        t2 = time.perf_counter()
        return RegistrationResult(pose=pose, trajectory=np.stack([T_init_t[0].numpy(), pose]),
                                  timings={"setup_s": setup_s, "render_s": t1 - t0, "net_s": t2 - t1})


def offsetnet() -> OffsetNetMethod:
    """`offsetnet`: the shipped OffsetNet weights."""
    return OffsetNetMethod()
