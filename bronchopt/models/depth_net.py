"""Monocular relative depth from a bronchoscope frame (DESIGN §5 "Depth estimator").

The DiffRend refiner compares the depth rendered at a pose with a pseudo depth `d_e` estimated from the
RGB frame, after normalising both (`norm(d)`), so the estimator only has to be right **up to scale**.
Any object with this contract is a depth estimator (`DepthEstimator`):

    estimator(rgb: (B, 3, H, W) float in [0, 1]) -> (B, H, W) float, > 0, relative depth

The depth is z-depth along the optical axis (DESIGN §3) up to an unknown positive factor per image: a
larger value is farther. It is computed without gradient and does not edit its input.

The shipped estimator is one `DepthNet`, a small U-Net (about 0.9 M parameters) trained on rendered
phantom frames only (`bronchopt train depth`), averaged over the four quarter turns of the frame
(test-time augmentation, `DEFAULT_TTA`). Since session 10 it is the network trained on coarse voxel
copies with a noisy boundary and on ringed, oval large airways, as real segmentations show them
(BENCHMARKS.md "Session 10: phantom tracheas with cartilage rings"). `DepthEnsemble` averages several
networks over their own turns, for candidates (`depth_ensemble`); sessions 9 and 10 shipped one.
`DepthFallback` keeps one network's estimate unless its turns disagree (`disagreement`) and uses a
second network there; a candidate since session 13, not shipped. `DepthRouter` keeps it unless a
one-pass probe of a second network reads the frame differently (`log_depth_distance`). Since session 21
`bronchopt` (the pipeline methods, `register/pipeline.py`) reads depth with one, `load_looks_router`: the
shipped network, and the many-looks network (`LOOKS_CHECKPOINT`) where the two part on a frame without
a field-of-view mask; every other method keeps `load_depth_estimator()`. Routing masked frames too
halved the randomised-look error but made more pairs worse than the tracked pose, on masked frames
only (BENCHMARKS.md "Session 20", "Session 21"). Since session 22 `bronchopt` reads a masked frame
twice, with the many-looks network and with the shipped network on the frame with its black surround
filled (`SurroundFilled`), and keeps a pose only where the two registrations agree
(`register.pipeline.PipelineConfig.masked`).
Each network works at `DepthNetConfig.size` (128 x 128): a frame of another size is resized in
(bilinear, antialiased; a non-square frame is stretched) and the log-depth resized back. The network
predicts log-depth up to a shift; the estimator removes each image's mean log-depth and returns `exp`,
so its output has geometric mean 1 over the image.

    from bronchopt.models.depth_net import load_depth_estimator
    estimate = load_depth_estimator()            # the shipped estimator, CPU, eval mode
    d_e = estimate(rgb)                          # (B, H, W) relative depth

Another estimator plugs in by being such a callable, e.g. a MiDaS-like network, which predicts
*inverse* relative depth at its own resolution:

    class MidasEstimator:
        def __init__(self, net): self.net = net.eval()
        @torch.no_grad()
        def __call__(self, rgb):                                   # (B, 3, H, W) in [0, 1]
            x = F.interpolate(rgb, size=(384, 384), mode="bilinear", align_corners=False)
            inv = self.net((x - 0.5) / 0.5)                        # (B, 384, 384) inverse depth
            inv = F.interpolate(inv[:, None], size=rgb.shape[-2:], mode="bilinear")[:, 0]
            return 1.0 / inv.clamp_min(1e-6)                       # positive, relative
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Protocol, runtime_checkable

import torch
import torch.nn.functional as F
from torch import nn

from bronchopt.config import from_dict
from bronchopt.images import (detect_fov_mask, dihedral, dihedral_inverse, fill_outside, resize_map, resize_rgb,
                              rgb_to_tensor, rgb_to_uint8)
from bronchopt.models.checkpoint import WEIGHTS_DIR, build_from_checkpoint, parameter_count, save_checkpoint

__all__ = [
    "DepthEstimator",
    "DepthNetConfig",
    "DepthNet",
    "DepthNetOutput",
    "DepthNetEstimator",
    "DepthEnsemble",
    "depth_ensemble",
    "DepthFallback",
    "DepthRouter",
    "disagreement",
    "log_depth_distance",
    "has_fov_mask",
    "load_depth_estimator",
    "load_looks_router",
    "save_depth_net",
    "parameter_count",
    "SHIPPED_CHECKPOINT",
    "LOOKS_CHECKPOINT",
    "LOOKS_ROUTE_DISTANCE",
    "CHECKPOINT_FORMAT",
]

SHIPPED_CHECKPOINT = WEIGHTS_DIR / "depth_net.pt"
LOOKS_CHECKPOINT = WEIGHTS_DIR / "depth_net_looks.pt"
"""The network of many looks: the shipped network fine-tuned on the training look and the randomised
one (session 13's ctrl; `depth_net_looks.json` holds its training record). `bronchopt` routes frames
the shipped network reads unlike it to this one (`load_looks_router`)."""
CHECKPOINT_FORMAT = "bronchopt-depth-net/1"


@runtime_checkable
class DepthEstimator(Protocol):
    """Anything that maps RGB frames to positive relative depth of the same size.

    `__call__(rgb)`: rgb `(B, 3, H, W)` float in [0, 1] -> `(B, H, W)` float, every value > 0 and
    finite, z-depth up to a positive factor per image (farther is larger). No gradient is needed; the
    input must not be modified.
    """

    def __call__(self, rgb: torch.Tensor) -> torch.Tensor: ...


@dataclass(frozen=True)
class DepthNetConfig:
    """Architecture of `DepthNet` (saved inside every checkpoint).

    Attributes:
        size: side (px) of the square frame the network sees; must be a multiple of 2^len(channels).
        channels: feature widths of the encoder levels, at 1/2, 1/4, ... of `size`; the decoder mirrors them.
        head_channels: width of the full-resolution refinement that sees the RGB frame again.
    """

    size: int = 128
    channels: tuple[int, ...] = (16, 32, 64, 96, 128)
    head_channels: int = 8

    def __post_init__(self) -> None:
        object.__setattr__(self, "channels", tuple(int(c) for c in self.channels))
        if len(self.channels) < 2 or min(self.channels) < 1 or self.head_channels < 1:
            raise ValueError("DepthNetConfig needs at least two positive encoder widths and a positive head width")
        if self.size < 2 ** len(self.channels) or self.size % 2 ** len(self.channels):
            raise ValueError(f"size must be a positive multiple of {2 ** len(self.channels)}, got {self.size}")



@dataclass(frozen=True)
class DepthNetOutput:
    """Result of `DepthNet.forward`.

    Attributes:
        log_depth: (B, S, S) log relative depth, defined up to an additive constant per image.
    """

    log_depth: torch.Tensor

    @property
    def depth(self) -> torch.Tensor:
        """(B, S, S) positive relative depth with geometric mean 1 per image."""
        z = self.log_depth
        return torch.exp(z - z.mean(dim=(-2, -1), keepdim=True))


def _conv_bn_relu(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride=stride, padding=1, bias=False),
                         nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class _Up(nn.Module):
    """Bilinear x2, concatenate the skip connection, two 3x3 convolutions."""

    def __init__(self, cin: int, cskip: int, cout: int) -> None:
        super().__init__()
        self.block = nn.Sequential(_conv_bn_relu(cin + cskip, cout), _conv_bn_relu(cout, cout))

    def forward(self, x: torch.Tensor, skip: torch.Tensor) -> torch.Tensor:
        x = F.interpolate(x, size=skip.shape[-2:], mode="bilinear", align_corners=False)
        return self.block(torch.cat([x, skip], dim=1))


class DepthNet(nn.Module):
    """U-Net from an RGB frame to log relative depth.

    The first convolution has stride 2, so the deepest features are at `size / 2^len(channels)` and the
    widest decoder output at `size / 2`; a light head at full resolution (upsampled features and the
    RGB frame) sharpens the depth edges (carina, bifurcation ridges).
    """

    def __init__(self, config: DepthNetConfig = DepthNetConfig()) -> None:
        super().__init__()
        self.config = config
        ch = config.channels
        self.down = nn.ModuleList()
        cin = 3
        for c in ch:
            self.down.append(nn.Sequential(_conv_bn_relu(cin, c, stride=2), _conv_bn_relu(c, c)))
            cin = c
        self.up = nn.ModuleList(_Up(ch[i + 1], ch[i], ch[i]) for i in reversed(range(len(ch) - 1)))
        self.head = nn.Sequential(_conv_bn_relu(ch[0] + 3, config.head_channels),
                                  nn.Conv2d(config.head_channels, 1, 3, padding=1))

    def forward(self, rgb: torch.Tensor) -> DepthNetOutput:
        """rgb: (B, 3, S, S) float in [0, 1], S = `config.size` -> `DepthNetOutput` (B, S, S)."""
        # Centre the input so the first layer's biasless convolutions see zero-mean data.
        x = rgb - 0.5
        skips = []
        for block in self.down:
            x = block(x)
            skips.append(x)
        for up, skip in zip(self.up, reversed(skips[:-1])):
            x = up(x, skip)
        x = F.interpolate(x, size=rgb.shape[-2:], mode="bilinear", align_corners=False)
        return DepthNetOutput(log_depth=self.head(torch.cat([x, rgb - 0.5], dim=1))[:, 0])


TTA_ELEMENTS = {1: (0,), 2: (0, 4), 4: (0, 1, 2, 3), 8: tuple(range(8))}
"""Test-time augmentation: the elements of the square's symmetry group (`images.dihedral`) whose
predictions are averaged, by their count: 1 none, 2 the left-right flip, 4 the quarter turns, 8 all.
The network was trained under all eight (`train/depth.py`), and a light at the lens makes the image
formation symmetric under them (for a centred principal point)."""

DEFAULT_TTA = 4
"""The test-time augmentation of `load_depth_estimator` (a count in `TTA_ELEMENTS`): the four quarter
turns. Chosen on phantoms only (BENCHMARKS.md "Session 6: ... test-time augmentation"): `diffrend-best`
on the pooled coarse-voxel selection sets 0.766 / 0.1175 -> 0.735 / 0.1117 mm / rad, on the 0.5 mm sets
0.625 / 0.1145 -> 0.649 / 0.1158 (within the rule's bound), worse 2.1 % on each; the flip alone (2) was
worse on the coarse sets. It costs three more network passes per frame (~35 ms on one thread)."""


class DepthNetEstimator:
    """A `DepthEstimator` around a `DepthNet`: resizes in and out, no gradient, never edits its input.

    Args:
        net: the network; it is put in eval mode.
        tta: test-time augmentation, a count in `TTA_ELEMENTS`: the log-depths predicted for that many
            flips / quarter turns of the image are turned back and averaged (`tta` times the cost).
    """

    def __init__(self, net: DepthNet, tta: int = 1, elements: tuple[int, ...] | None = None) -> None:
        if tta not in TTA_ELEMENTS:
            raise ValueError(f"tta must be one of {sorted(TTA_ELEMENTS)}, got {tta!r}")
        if elements is not None and (not elements or any(k not in range(8) for k in elements)):
            raise ValueError(f"elements must be a non-empty tuple of dihedral indices 0-7, got {elements!r}")
        self.net = net.eval()
        self.tta = tta if elements is None else len(elements)
        self.elements = TTA_ELEMENTS[tta] if elements is None else tuple(elements)

    @property
    def device(self) -> torch.device:
        return next(self.net.parameters()).device

    def to(self, device: str | torch.device) -> "DepthNetEstimator":
        self.net.to(device)
        return self

    @torch.no_grad()
    def __call__(self, rgb: torch.Tensor) -> torch.Tensor:
        """rgb: (B, 3, H, W) float in [0, 1] -> (B, H, W) positive relative depth, geometric mean 1 per image.

        Runs on the network's device and returns on the input's device, in float32.
        """
        return _relative_depth(self.log_depth(rgb), rgb)

    @torch.no_grad()
    def log_depth(self, rgb: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) in [0, 1] -> (B, h, w) log-depth (any additive constant) at the network's size,
        on its device: the mean over `elements` of the predictions for the transformed images, each
        turned back."""
        return self.element_log_depths(rgb).mean(0)

    @torch.no_grad()
    def element_log_depths(self, rgb: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) in [0, 1] -> (E, B, h, w): the log-depth predicted for each of the E `elements`
        (one batch of every transformed image), turned back, at the network's size, on its device."""
        _check_rgb(rgb)
        x = resize_rgb(rgb.to(self.device, torch.float32), self.net.config.size)
        ks, B = self.elements, x.shape[0]
        zk = self.net(torch.cat([dihedral(x, k) for k in ks])).log_depth
        return torch.stack([dihedral_inverse(zk[i * B:(i + 1) * B], k) for i, k in enumerate(ks)])


class DepthEnsemble:
    """A `DepthEstimator` that averages the log-depths of several `DepthNetEstimator`s (each with its
    own test-time elements), weighted by their numbers of elements: two networks that split the four
    quarter turns cost what one network with `tta` 4 costs.

    Args:
        members: the estimators (networks of the same input size).
    """

    def __init__(self, members: list[DepthNetEstimator]) -> None:
        if not members:
            raise ValueError("a DepthEnsemble needs at least one member")
        self.members = list(members)

    @property
    def tta(self) -> int:
        return sum(m.tta for m in self.members)

    @property
    def device(self) -> torch.device:
        return self.members[0].device

    @torch.no_grad()
    def __call__(self, rgb: torch.Tensor) -> torch.Tensor:
        """rgb: (B, 3, H, W) float in [0, 1] -> (B, H, W) positive relative depth, geometric mean 1 per image."""
        n = sum(len(m.elements) for m in self.members)
        return _relative_depth(sum(len(m.elements) * m.log_depth(rgb).to(self.device) for m in self.members) / n, rgb)


def disagreement(z: torch.Tensor) -> torch.Tensor:
    """(E, B, h, w) log-depths of E test-time elements (E >= 2) -> (B,): the mean over pixels of their
    variance across the elements, each with its image mean removed. A frame unlike a network's training
    views tends to give turns that disagree (BENCHMARKS.md "Session 13")."""
    if z.ndim != 4 or z.shape[0] < 2:
        raise ValueError(f"disagreement needs (E >= 2, B, h, w) log-depths, got shape {tuple(z.shape)}")
    z = z - z.mean(dim=(-2, -1), keepdim=True)
    return z.var(0).mean(dim=(-2, -1))


class _ReadsWithPrimary:
    """An estimator that answers for its `primary` `DepthNetEstimator`: its test-time augmentation (the
    count provenance records) and its device."""

    primary: DepthNetEstimator

    @property
    def tta(self) -> int:
        return self.primary.tta

    @property
    def device(self) -> torch.device:
        return self.primary.device


class DepthFallback(_ReadsWithPrimary):
    """A `DepthEstimator` that keeps `primary`'s estimate of an image unless the primary's test-time
    elements disagree on it by more than `max_disagreement` (`disagreement`); such an image is estimated
    by `fallback` instead. With a primary trained on our shading and a fallback trained on many looks,
    a frame like the primary's training views costs what the primary costs and gets its estimate
    exactly; only a frame it cannot read pays for the second network.

    Args:
        primary: a `DepthNetEstimator` with two or more elements.
        fallback: any estimator.
        max_disagreement: the largest disagreement at which the primary is kept (>= 0).
    """

    def __init__(self, primary: DepthNetEstimator, fallback, max_disagreement: float) -> None:
        if len(primary.elements) < 2:
            raise ValueError("a DepthFallback's primary needs at least two test-time elements")
        if not max_disagreement >= 0:
            raise ValueError(f"max_disagreement must be >= 0, got {max_disagreement!r}")
        self.primary, self.fallback, self.max_disagreement = primary, fallback, float(max_disagreement)

    @torch.no_grad()
    def __call__(self, rgb: torch.Tensor) -> torch.Tensor:
        """rgb: (B, 3, H, W) float in [0, 1] -> (B, H, W) positive relative depth, geometric mean 1 per image."""
        z = self.primary.element_log_depths(rgb)
        depth = _relative_depth(z.mean(0), rgb)
        away = (disagreement(z) > self.max_disagreement).to(rgb.device)
        if away.any():
            depth[away] = self.fallback(rgb[away]).to(depth.dtype)
        return depth


def log_depth_distance(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(B, h, w), (B, h, w) log-depths (any additive constant each) -> (B,): the mean over pixels of the
    squared difference once each image's mean difference is removed, i.e. the scale-invariant error SI
    of one estimate against the other (`eval.metrics.scale_invariant_log`, DESIGN §6)."""
    if a.shape != b.shape or a.ndim != 3:
        raise ValueError(f"log_depth_distance needs two (B, h, w) log-depths of one shape, got {tuple(a.shape)} "
                         f"and {tuple(b.shape)}")
    d = a - b
    return (d - d.mean(dim=(-2, -1), keepdim=True)).pow(2).mean(dim=(-2, -1))


class DepthRouter(_ReadsWithPrimary):
    """A `DepthEstimator` that reads a frame with `primary` (a network of our shading) unless a probe of
    `secondary` (a network of many looks, its first test-time element) reads it differently: where the
    two estimates lie more than `max_distance` apart (`log_depth_distance`), the frame is estimated by
    `secondary` with all its elements instead. On our shading the two networks agree, and the frame gets
    the primary's estimate exactly; on a look the primary never saw they part, and the secondary, which
    saw many, reads it (BENCHMARKS.md "Session 20", where it failed its rule, and "Session 21", where it
    passed with `keep_masked`). Costs the primary's elements plus one, and the secondary's other
    elements where it routes.

    Args:
        primary: a `DepthNetEstimator`.
        secondary: a `DepthNetEstimator` of the same input size.
        max_distance: the largest distance at which the primary is kept (>= 0).
        keep_masked: a frame with a field-of-view mask (the black surround `images.detect_fov_mask`
            finds) keeps the primary's estimate whatever the distance. The secondary reads such frames
            far better, but no evidence gate found on phantoms tells its good poses there from its bad
            ones, while the primary's poor estimate there makes the shipped gate keep `T_init`
            (BENCHMARKS.md "Session 21"). `bronchopt` registers such frames with both readings instead
            (`register.pipeline.PipelineConfig.masked`, session 22).
    """

    def __init__(self, primary: DepthNetEstimator, secondary: DepthNetEstimator, max_distance: float,
                 keep_masked: bool = False) -> None:
        if primary.net.config.size != secondary.net.config.size:
            raise ValueError(f"a DepthRouter's networks need one input size, got {primary.net.config.size} "
                             f"and {secondary.net.config.size}")
        if not max_distance >= 0:
            raise ValueError(f"max_distance must be >= 0, got {max_distance!r}")
        self.primary, self.secondary, self.max_distance = primary, secondary, float(max_distance)
        self.keep_masked = bool(keep_masked)
        first, rest = secondary.elements[:1], secondary.elements[1:]
        self._probe = DepthNetEstimator(secondary.net, elements=first)
        self._rest = DepthNetEstimator(secondary.net, elements=rest) if rest else None

    @torch.no_grad()
    def distance(self, rgb: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """rgb: (B, 3, H, W) in [0, 1] -> (the primary's log-depth (B, h, w), the probe's (1, B, h, w), both
        at the networks' size, and their `log_depth_distance` (B,))."""
        z = self.primary.log_depth(rgb)
        probe = self._probe.element_log_depths(rgb).to(z.device)
        return z, probe, log_depth_distance(z, probe[0])

    @torch.no_grad()
    def route(self, rgb: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """rgb: (B, 3, H, W) in [0, 1] -> (log-depth (B, h, w) at the networks' size, routed (B,) bool:
        True where the secondary read the frame)."""
        z, probe, dist = self.distance(rgb)
        away = dist > self.max_distance
        if self.keep_masked and away.any():
            away = away & ~has_fov_mask(rgb).to(away.device)
        if away.any():
            zs = probe[:, away]
            if self._rest is not None:
                zs = torch.cat([zs, self._rest.element_log_depths(rgb[away.to(rgb.device)]).to(z.device)])
            z = z.clone()
            z[away] = zs.mean(0).to(z.dtype)
        return z, away

    @torch.no_grad()
    def __call__(self, rgb: torch.Tensor) -> torch.Tensor:
        """rgb: (B, 3, H, W) float in [0, 1] -> (B, H, W) positive relative depth, geometric mean 1 per image."""
        return _relative_depth(self.route(rgb)[0], rgb)


class SurroundFilled(_ReadsWithPrimary):
    """A `DepthEstimator` that reads a frame with a field-of-view mask (the black surround
    `images.detect_fov_mask` finds) after filling the surround from the nearest pixel inside
    (`images.fill_outside`), and any other frame as it is. The shipped network never saw a surround:
    on masked randomised-look phantom frames filling it halved its error inside the field of view
    (mean SI 0.115 -> 0.063), while the many-looks network, which saw masks, read them as well either
    way (0.026; BENCHMARKS.md "Session 22"). `bronchopt`'s second reading of a masked frame
    (`register.pipeline.PipelineConfig.masked`).

    Args:
        primary: a `DepthNetEstimator`.
    """

    def __init__(self, primary: DepthNetEstimator) -> None:
        self.primary = primary

    @torch.no_grad()
    def __call__(self, rgb: torch.Tensor) -> torch.Tensor:
        """rgb: (B, 3, H, W) float in [0, 1] -> (B, H, W) positive relative depth, geometric mean 1 per image."""
        _check_rgb(rgb)
        frames = []
        for x in rgb:
            u8 = rgb_to_uint8(x)
            inside = detect_fov_mask(u8)
            frames.append(x if inside is None else rgb_to_tensor(fill_outside(u8, inside)).to(rgb))
        return self.primary(torch.stack(frames))


def has_fov_mask(rgb: torch.Tensor) -> torch.Tensor:
    """rgb: (B, 3, H, W) in [0, 1] -> (B,) bool: True where the frame shows a scope's field-of-view mask
    (`images.detect_fov_mask` of its uint8 image, the verifier's own test)."""
    return torch.tensor([detect_fov_mask(rgb_to_uint8(x)) is not None for x in rgb], dtype=torch.bool)


LOOKS_ROUTE_DISTANCE = 0.021619725208729585
"""The `DepthRouter` threshold of `load_looks_router`: the 99th percentile of the distance between the
shipped network and the probe of the many-looks network over 3,840 training-look phantom frames
(`benchmarks/bench_depth_route.py --calibrate`; BENCHMARKS.md "Session 20, rule 2"), so that about 1 %
of such frames take the many-looks network."""


def load_looks_router(tta: int | None = None) -> DepthRouter:
    """`bronchopt`'s depth estimator: a `DepthRouter` from the shipped network (`SHIPPED_CHECKPOINT`)
    to the many-looks network (`LOOKS_CHECKPOINT`) at `LOOKS_ROUTE_DISTANCE`, each with `tta` elements
    (None: `DEFAULT_TTA`), keeping the shipped network on frames with a field-of-view mask
    (`keep_masked`). On the training look it is the shipped network on 99 % of frames; on another
    look without a mask it reads the frame with the network that saw many (BENCHMARKS.md "Session 21")."""
    return DepthRouter(load_depth_estimator(None, tta), load_depth_estimator(LOOKS_CHECKPOINT, tta),
                       LOOKS_ROUTE_DISTANCE, keep_masked=True)


def _check_rgb(rgb: torch.Tensor) -> None:
    if rgb.ndim != 4 or rgb.shape[1] != 3:
        raise ValueError(f"rgb must be (B, 3, H, W), got shape {tuple(rgb.shape)}")


def _relative_depth(z: torch.Tensor, rgb: torch.Tensor) -> torch.Tensor:
    """A log-depth `z (B, h, w)` resized to `rgb (B, 3, H, W)`'s size, as positive relative depth with
    geometric mean 1 per image, on rgb's device."""
    z = resize_map(z, rgb.shape[-2:])
    return torch.exp(z - z.mean(dim=(-2, -1), keepdim=True)).to(rgb.device)


def depth_ensemble(members: list[tuple[str | Path | None, tuple[int, ...]]]) -> "DepthEnsemble":
    """A `DepthEnsemble` of checkpoints, each `(path, dihedral elements)`; a path None is the shipped
    `depth_net.pt` (`load_depth_net`).

    Raises:
        InputError: a file is missing or is not a depth-network checkpoint.
    """
    return DepthEnsemble([DepthNetEstimator(load_depth_net(path), elements=tuple(ks)) for path, ks in members])


def save_depth_net(net: DepthNet, path: str | Path, meta: dict | None = None, half: bool = True) -> None:
    """Write an inference checkpoint (`models/checkpoint.py`): architecture, weights (float16 when
    `half`), `meta`."""
    save_checkpoint(net, path, CHECKPOINT_FORMAT, asdict(net.config), meta, half)


def load_depth_net(path: str | Path | None = None) -> DepthNet:
    """Load a `DepthNet` checkpoint (CPU, eval mode): a file written by `save_depth_net`; None = the
    checkpoint shipped in `bronchopt/weights/depth_net.pt`.

    Raises:
        InputError: the file is missing or is not a depth-network checkpoint.
    """
    path = SHIPPED_CHECKPOINT if path is None else Path(path)
    net, _ = build_from_checkpoint(path, CHECKPOINT_FORMAT, "depth-network", "bronchopt train depth",
                                   lambda c: DepthNet(from_dict(DepthNetConfig, c)))
    return net


def load_depth_estimator(path: str | Path | None = None, tta: int | None = None) -> DepthEstimator:
    """Load a depth estimator (CPU, eval mode, no gradient).

    Args:
        path: a file written by `save_depth_net` (e.g. `RUN_DIR/depth_net.pt` of `bronchopt train
            depth`), loaded as one `DepthNetEstimator`; None = the shipped `bronchopt/weights/depth_net.pt`.
        tta: test-time augmentation (`DepthNetEstimator`); None = `DEFAULT_TTA` (the shipped setting).
    Raises:
        InputError: a file is missing or is not a depth-network checkpoint.
    """
    return DepthNetEstimator(load_depth_net(path), DEFAULT_TTA if tta is None else tta)

