"""Depth, hit triangles and normals by ray casting a triangle mesh with Embree (through `embreex`).

A `Raycaster` is built once per mesh (the BVH build is the expensive part) and then casts one ray per
pixel for any pose and camera. Rays leave the camera centre along `R @ [x, y, 1]` (camera-frame
directions with z = 1, see `Camera.ray_directions`), so Embree's ray parameter `t` is the z-depth in mm
directly (DESIGN §3). Nothing here is differentiable; `render.diff` re-intersects the hit triangles in
torch for gradients w.r.t. the pose.

We call `EmbreeScene.run(origins, dirs, output=1)` ourselves rather than trimesh's ray wrapper, which
is about 3x slower for distances (DESIGN §8). `embreex` casts single rays in a loop, but releases the
GIL while it does, so a cast can also be split over threads (`Raycaster.threaded`: the same hits, each
ray cast alone, ~1.7x faster on two free cores). Throughput over many frames comes from a process pool,
one scene per worker (a `Raycaster` pickles by its mesh and rebuilds the scene on load).
"""

from __future__ import annotations

import contextlib
import os
import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from functools import lru_cache
from typing import Iterator

import numpy as np
import torch
import trimesh
from embreex import rtcore_scene
from embreex.mesh_construction import TriangleMesh

from bronchopt.geometry.camera import Camera

# Embree reports a miss as tfar left at its initial value (1e37) and primID = -1.
_MISS = -1
# A threaded cast splits only casts of at least this many rays per thread: below it, handing the
# pieces to the threads costs about what it saves.
_MIN_RAYS_PER_THREAD = 1024
_POOL_LOCK = threading.Lock()
_POOL: ThreadPoolExecutor | None = None
_POOL_SIZE = 0  # its threads


@dataclass(frozen=True)
class RayHits:
    """One ray per pixel, cast from the camera centre.

    Attributes:
        depth: (B, H, W) float32, z-depth in mm; 0 where the ray hits nothing.
        tri_id: (B, H, W) int64, index of the hit face in the mesh; -1 where the ray hits nothing.
        normal_world: (B, H, W, 3) float32, unit normal of the hit face in world coordinates, as the
            mesh stores it (into the lumen for an airway mesh, i.e. towards the camera); 0 on misses.
        bary: (B, H, W, 3) float32 barycentric weights of the hit point on its face's three vertices
            (0 on misses).
        vertex_ids: (B, H, W, 3) int64 the hit face's vertex indices (0 on misses, where `bary` is 0).
    """

    depth: torch.Tensor
    tri_id: torch.Tensor
    normal_world: torch.Tensor
    bary: torch.Tensor | None = None
    vertex_ids: torch.Tensor | None = None

    def interpolate(self, vertex_values: torch.Tensor) -> torch.Tensor:
        """Per-vertex values `(V, C)` interpolated at each hit with its barycentric weights, `(B, H, W, C)`
        (0 on misses). Smooth shading normals and anatomy-fixed textures come from here."""
        if self.bary is None or self.vertex_ids is None:
            raise ValueError("these hits carry no barycentric coordinates")
        B, H, W = self.depth.shape
        g = vertex_values[self.vertex_ids.reshape(-1)].reshape(B, H, W, 3, -1)
        w = self.bary[..., None]
        # Explicit sum: torch's reduction over a size-3 axis is several times slower on the CPU.
        return w[..., 0, :] * g[..., 0, :] + w[..., 1, :] * g[..., 1, :] + w[..., 2, :] * g[..., 2, :]

    @property
    def valid(self) -> torch.Tensor:
        """(B, H, W) bool, True where the ray hit the mesh."""
        return self.tri_id >= 0

    def points_cam(self, camera: Camera) -> torch.Tensor:
        """Hit points in the camera frame, (B, H, W, 3) float32 mm (the origin on misses)."""
        return self.depth[..., None] * _rays_cam_torch(camera)

    def points_world(self, T_world_cam: torch.Tensor | np.ndarray, camera: Camera) -> torch.Tensor:
        """Hit points `o + t * d` in world coordinates, (B, H, W, 3) float32 mm.

        `T_world_cam` (4, 4) or (B, 4, 4) is the pose the rays were cast from. Misses give the camera
        centre (t = 0); mask them with `valid`.
        """
        T = _as_batch_torch(T_world_cam, self.depth.shape[0])
        R, t = T[:, None, :3, :3], T[:, None, None, :3, 3]
        return self.points_cam(camera) @ R.transpose(-1, -2) + t

    def normals_cam(self, T_world_cam: torch.Tensor | np.ndarray) -> torch.Tensor:
        """Hit-face normals in the camera frame `R^T n`, (B, H, W, 3) float32; 0 on misses."""
        T = _as_batch_torch(T_world_cam, self.depth.shape[0])
        return self.normal_world @ T[:, None, :3, :3]


class Raycaster:
    """An Embree scene of one triangle mesh, ready to cast per-pixel rays.

    Args:
        vertices: (V, 3) world mm.
        faces: (F, 3) vertex indices; the winding sets the face normals (right-hand rule), which an
            airway mesh orients into the lumen.
        robust: Embree's robust traversal (`RTC_SCENE_FLAG_ROBUST`, embreex's default), which never
            lets a ray slip through the shared edge of two triangles. Without it the 200k-face ATM'22
            mesh casts about 25 % faster, and 4 of 18.6 M rays (466 centerline poses at 200x200)
            leaked through the wall to a miss (`benchmarks/bench_render.py`).
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, robust: bool = True) -> None:
        vertices = np.ascontiguousarray(vertices, dtype=np.float64)
        faces = np.ascontiguousarray(faces, dtype=np.int64)
        if vertices.ndim != 2 or vertices.shape[1] != 3:
            raise ValueError(f"vertices must be (V, 3), got {vertices.shape}")
        if faces.ndim != 2 or faces.shape[1] != 3 or len(faces) == 0:
            raise ValueError(f"faces must be (F, 3) with F > 0, got {faces.shape}")
        if faces.min() < 0 or faces.max() >= len(vertices):
            raise ValueError("faces index vertices out of range")
        self.vertices = vertices
        self.faces = faces
        self.robust = bool(robust)
        tri = vertices[faces]
        normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        length = np.linalg.norm(normals, axis=1, keepdims=True)
        # Degenerate faces keep a zero normal rather than NaN; Embree never reports hits on them.
        normals = np.divide(normals, length, out=np.zeros_like(normals), where=length > 0)
        self.face_normals = normals
        # A trailing zero row so that indexing with tri_id = -1 (a miss) yields a zero normal.
        self._normals_pad = np.concatenate([normals, np.zeros((1, 3))]).astype(np.float32)
        self._faces_pad = np.concatenate([self.faces, np.zeros((1, 3), dtype=np.int64)])
        self._vertex_normals: np.ndarray | None = None
        self.threads = 1
        """threads one cast is split over (`threaded`); 1: the calling thread alone."""
        self._build_scene()

    @classmethod
    def from_mesh(cls, mesh: trimesh.Trimesh, robust: bool = True) -> "Raycaster":
        """Build from a trimesh mesh (world mm, normals as wound)."""
        return cls(np.asarray(mesh.vertices), np.asarray(mesh.faces), robust=robust)

    def _build_scene(self) -> None:
        self._scene = rtcore_scene.EmbreeScene(robust=self.robust)
        TriangleMesh(
            scene=self._scene,
            vertices=self.vertices.astype(np.float32),
            indices=self.faces.astype(np.int32),
        )
        # Embree commits (builds the BVH) on the first query; do it now so timings and errors
        # belong to construction, not to the first render.
        probe = np.zeros((1, 3), dtype=np.float32)
        self._scene.run(probe, probe + np.float32([0.0, 0.0, 1.0]), output=1)

    def __getstate__(self) -> dict:
        return {"vertices": self.vertices, "faces": self.faces, "robust": self.robust}

    def __setstate__(self, state: dict) -> None:
        self.__init__(state["vertices"], state["faces"], robust=state["robust"])

    @property
    def num_faces(self) -> int:
        return len(self.faces)

    @contextlib.contextmanager
    def threaded(self, threads: int) -> Iterator["Raycaster"]:
        """Within the block, every cast of this raycaster is split over `threads` threads (where it
        has at least `_MIN_RAYS_PER_THREAD` rays per thread). Each ray is still cast alone, so the hits
        are the same to the bit; it pays only where that many cores are free, e.g. one frame at a time
        on a live system (`PipelineConfig.overlap`), not inside a process pool that already fills them."""
        if threads < 1:
            raise ValueError(f"threads must be >= 1, got {threads}")
        before, self.threads = self.threads, int(threads)
        try:
            yield self
        finally:
            self.threads = before

    def intersect(self, origins: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Cast arbitrary rays.

        Args:
            origins: (N, 3) world mm.
            directions: (N, 3), not necessarily unit.
        Returns:
            t: (N,) float32 ray parameter of the first hit (hit = origin + t * direction), 0 on a miss.
            tri_id: (N,) int64 hit face index, -1 on a miss.
        """
        t, tri_id, _ = self._run(origins, directions)
        return t, tri_id

    def _run(self, origins: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """`intersect` plus the hits' barycentric weights (N, 3) float32 (0 on misses)."""
        origins = np.ascontiguousarray(origins, dtype=np.float32)
        directions = np.ascontiguousarray(directions, dtype=np.float32)
        out = self._scene_run(origins, directions)
        tri_id = out["primID"].astype(np.int64)
        miss = tri_id == _MISS
        t = out["tfar"]
        t[miss] = 0.0
        u, v = out["u"], out["v"]
        bary = np.stack([1.0 - u - v, u, v], axis=1)
        bary[miss] = 0.0
        return t, tri_id, bary

    def _scene_run(self, origins: np.ndarray, directions: np.ndarray) -> dict[str, np.ndarray]:
        """Embree's first hits of rays `(N, 3)` float32, in `self.threads` contiguous pieces at once."""
        n = len(origins)
        pieces = min(self.threads, n // _MIN_RAYS_PER_THREAD)
        if pieces <= 1:
            return self._scene.run(origins, directions, output=1)
        b = np.linspace(0, n, pieces + 1).astype(int)
        # the calling thread casts the first piece itself, the pool's threads the others
        rest = [_cast_pool(pieces - 1).submit(self._scene.run, origins[b[i]:b[i + 1]], directions[b[i]:b[i + 1]],
                                              output=1) for i in range(1, pieces)]
        outs = [self._scene.run(origins[:b[1]], directions[:b[1]], output=1)] + [f.result() for f in rest]
        return {key: np.concatenate([o[key] for o in outs]) for key in outs[0]}

    @property
    def vertex_normals(self) -> np.ndarray:
        """(V, 3) float32 unit vertex normals: the area-weighted mean of the adjacent faces' normals, so
        they point into the lumen like the faces (computed once)."""
        if self._vertex_normals is None:
            tri = self.vertices[self.faces]
            area_normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
            acc = np.zeros_like(self.vertices)
            for k in range(3):
                np.add.at(acc, self.faces[:, k], area_normals)
            length = np.linalg.norm(acc, axis=1, keepdims=True)
            self._vertex_normals = np.divide(acc, length, out=np.zeros_like(acc), where=length > 0).astype(np.float32)
        return self._vertex_normals

    def face_normals_of(self, tri_id: torch.Tensor) -> torch.Tensor:
        """World normals `(..., 3)` float32 of the faces `tri_id (...)` (int, -1: a miss, normal 0)."""
        ids = tri_id.numpy()
        return torch.from_numpy(np.take(self._normals_pad, ids, axis=0))

    def cast(self, T_world_cam: torch.Tensor | np.ndarray, camera: Camera) -> RayHits:
        """Cast one ray per pixel from each pose.

        Args:
            T_world_cam: (4, 4) or (B, 4, 4) camera-to-world pose(s), torch or numpy (mm).
            camera: intrinsics of the (H, W) image.
        Returns:
            `RayHits` with leading batch size B (1 for a single (4, 4) pose).
        """
        T = _as_batch_numpy(T_world_cam)
        B, H, W = T.shape[0], camera.height, camera.width
        R = T[:, :3, :3].astype(np.float32)
        centres = T[:, :3, 3].astype(np.float32)
        rays = _rays_cam_numpy(camera)  # (HW, 3), z = 1
        dirs = np.matmul(rays[None], R.transpose(0, 2, 1)).reshape(-1, 3)
        origins = np.repeat(centres, H * W, axis=0)
        t, tri_id, bary = self._run(origins, dirs)
        return RayHits(
            depth=torch.from_numpy(t.reshape(B, H, W)),
            tri_id=torch.from_numpy(tri_id.reshape(B, H, W)),
            # np.take gathers rows ~3x faster than fancy indexing (measured in bench_render.py).
            normal_world=torch.from_numpy(np.take(self._normals_pad, tri_id, axis=0).reshape(B, H, W, 3)),
            bary=torch.from_numpy(bary.reshape(B, H, W, 3)),
            vertex_ids=torch.from_numpy(np.take(self._faces_pad, tri_id, axis=0).reshape(B, H, W, 3)),
        )


def _cast_pool(threads: int) -> ThreadPoolExecutor:
    """The process's thread pool for split casts' other pieces, grown to at least `threads` threads
    (made on first use)."""
    global _POOL, _POOL_SIZE
    with _POOL_LOCK:
        if _POOL is None or _POOL_SIZE < threads:
            if _POOL is not None:
                _POOL.shutdown(wait=False)
            _POOL, _POOL_SIZE = ThreadPoolExecutor(max_workers=threads, thread_name_prefix="bronchopt-cast"), threads
        return _POOL


def _forget_pool() -> None:
    """In a forked child: the parent's pool threads do not exist there, so a split cast makes a new pool."""
    global _POOL, _POOL_SIZE
    _POOL, _POOL_SIZE = None, 0


os.register_at_fork(after_in_child=_forget_pool)


def _as_batch_numpy(T: torch.Tensor | np.ndarray) -> np.ndarray:
    T = T.detach().cpu().numpy() if isinstance(T, torch.Tensor) else np.asarray(T)
    T = T.astype(np.float64, copy=False)
    if T.shape == (4, 4):
        T = T[None]
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise ValueError(f"T_world_cam must be (4, 4) or (B, 4, 4), got {T.shape}")
    return T


def _as_batch_torch(T: torch.Tensor | np.ndarray, batch: int) -> torch.Tensor:
    T = torch.as_tensor(_as_batch_numpy(T), dtype=torch.float32)
    if T.shape[0] != batch:
        raise ValueError(f"pose batch {T.shape[0]} does not match the hits' batch {batch}")
    return T


@lru_cache(maxsize=16)
def _rays_cam_numpy(camera: Camera) -> np.ndarray:
    rays = camera.ray_directions(dtype=torch.float64).reshape(-1, 3).numpy().astype(np.float32)
    rays.setflags(write=False)
    return rays


def _rays_cam_torch(camera: Camera) -> torch.Tensor:
    return camera.ray_directions(dtype=torch.float32)
