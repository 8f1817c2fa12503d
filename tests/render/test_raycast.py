"""Embree ray casting against closed-form depths on a faceted tube (no ../shared needed)."""

import math
import pickle

import numpy as np
import pytest
import torch
import trimesh

from bronchopt.geometry.camera import DEFAULT_CAMERA, Camera
from bronchopt.geometry.se3 import look_along, right_perturb
from bronchopt.render.raycast import Raycaster

F64 = torch.float64
RADIUS, LENGTH, SECTIONS = 5.0, 200.0, 64
# The tube spans z in [-100, 100]; the camera sits on its axis, 10 mm inside the near cap.
Z_CAMERA = -90.0
CAMERA = DEFAULT_CAMERA.resized(64, 64)


def tube_mesh() -> trimesh.Trimesh:
    """A closed regular 64-gon prism along z, normals into the lumen (trimesh's cylinder, inverted)."""
    mesh = trimesh.creation.cylinder(radius=RADIUS, height=LENGTH, sections=SECTIONS)
    mesh.invert()
    return mesh


@pytest.fixture(scope="module")
def raycaster() -> Raycaster:
    return Raycaster.from_mesh(tube_mesh())


def axis_pose(z: float = Z_CAMERA, roll: float = 0.3) -> torch.Tensor:
    return look_along(torch.tensor([0.0, 0.0, z], dtype=F64), torch.tensor([0.0, 0.0, 1.0], dtype=F64), roll=roll)


def world_rays(T: torch.Tensor, camera: Camera) -> torch.Tensor:
    """(H, W, 3) world directions R @ [x, y, 1] of each pixel's ray."""
    return camera.ray_directions(dtype=F64) @ T[:3, :3].T


def analytic_wall_depth(direction_world: torch.Tensor) -> torch.Tensor:
    """z-depth `(...)` from the axis to the 64-gon wall along world directions `(..., 3)` with z = 1.

    trimesh puts the polygon's vertices at angles 2 pi k / N, so the facet holding azimuth phi has its
    normal at the facet's mid-angle and lies at the apothem r cos(pi / N) from the axis.
    """
    lateral = direction_world[..., :2]
    phi = torch.atan2(lateral[..., 1], lateral[..., 0]) % (2 * math.pi)
    sector = 2 * math.pi / SECTIONS
    mid = (torch.floor(phi / sector) + 0.5) * sector
    radial = RADIUS * math.cos(math.pi / SECTIONS) / torch.cos(phi - mid)
    return radial / torch.linalg.norm(lateral, dim=-1)


def test_every_pixel_hits_inside_a_closed_tube_and_the_far_cap_is_at_its_distance(raycaster):
    hits = raycaster.cast(axis_pose(), CAMERA)
    assert hits.depth.shape == (1, 64, 64) and hits.depth.dtype == torch.float32
    assert hits.tri_id.dtype == torch.int64 and hits.normal_world.shape == (1, 64, 64, 3)
    assert (hits.depth > 0).all() and hits.valid.all()
    centre = hits.depth[0, round(CAMERA.cy), round(CAMERA.cx)]
    # A ray within a pixel of the axis reaches the far cap; the cap is perpendicular to the optical
    # axis, so its z-depth is the axial distance for every pixel that sees it.
    assert centre.item() == pytest.approx(LENGTH / 2 - Z_CAMERA, abs=1e-3)


def test_wall_depth_matches_the_polygon_prism(raycaster):
    T = axis_pose()
    hits = raycaster.cast(T, CAMERA)
    directions = world_rays(T, CAMERA)
    assert torch.allclose(directions[..., 2], torch.ones(64, 64, dtype=F64))
    expected = analytic_wall_depth(directions)
    wall = Z_CAMERA + expected < LENGTH / 2 - 1.0  # pixels that see the wall, not the far cap
    assert wall.sum() > 0.9 * wall.numel()
    torch.testing.assert_close(hits.depth[0][wall].to(F64), expected[wall], rtol=1e-3, atol=0)
    # One pixel by hand: the top-left corner's ray leaves the axis at 1/tan(angle) = |lateral| per mm
    # of depth, so it meets the wall at about r / |lateral|.
    corner = directions[0, 0]
    assert hits.depth[0, 0, 0].item() == pytest.approx(RADIUS / float(torch.linalg.norm(corner[:2])), rel=2e-3)
    # The hit points lie on the wall, between the inscribed and circumscribed circles.
    radial = torch.linalg.norm(hits.points_world(T, CAMERA)[0][wall][:, :2], dim=-1)
    assert radial.min() >= RADIUS * math.cos(math.pi / SECTIONS) - 1e-4 and radial.max() <= RADIUS + 1e-4


def test_normals_face_the_camera_and_are_unit(raycaster):
    T = axis_pose()
    hits = raycaster.cast(T, CAMERA)
    n = hits.normal_world[0].to(F64)
    assert torch.allclose(torch.linalg.norm(n, dim=-1), torch.ones(64, 64, dtype=F64), atol=1e-6)
    assert ((n * world_rays(T, CAMERA)).sum(-1) < 0).all()
    # In the camera frame the same test reads n_c . [x, y, 1] < 0.
    n_cam = hits.normals_cam(T)[0]
    assert ((n_cam * CAMERA.ray_directions()).sum(-1) < 0).all()
    # Wall normals are radial (no z), cap normals point back along -z towards the camera.
    cap = hits.depth[0] > (LENGTH / 2 - Z_CAMERA) - 1e-3
    assert cap.any() and (~cap).any()
    assert torch.allclose(n[cap], torch.tensor([0.0, 0.0, -1.0], dtype=F64).expand(int(cap.sum()), 3), atol=1e-6)
    assert n[~cap][:, 2].abs().max() < 1e-6


def test_batch_equals_individual_casts(raycaster):
    poses = torch.stack([
        axis_pose(),
        axis_pose(z=-20.0, roll=1.7),
        right_perturb(axis_pose(z=10.0), torch.tensor([0.5, -0.3, 0.0, 0.1, -0.2, 0.4], dtype=F64)),
    ])
    batch = raycaster.cast(poses, CAMERA)
    assert batch.depth.shape == (3, 64, 64)
    for b in range(3):
        single = raycaster.cast(poses[b], CAMERA)
        assert torch.equal(batch.depth[b], single.depth[0])
        assert torch.equal(batch.tri_id[b], single.tri_id[0])
        assert torch.equal(batch.normal_world[b], single.normal_world[0])
    assert not torch.equal(batch.depth[0], batch.depth[1])


def test_a_cast_split_over_threads_gives_the_same_hits_to_the_bit(raycaster):
    poses = torch.stack([axis_pose(), right_perturb(axis_pose(z=10.0), torch.tensor([0.5, -0.3, 0.0, 0.1, -0.2, 0.4],
                                                                                       dtype=F64))])
    camera = DEFAULT_CAMERA.resized(96, 96)  # 2 x 9,216 rays: enough to split over 2 and 3 threads
    alone = raycaster.cast(poses, camera)
    rng = np.random.default_rng(0)
    origins = rng.uniform(-4, 4, (5000, 3)).astype(np.float32)
    dirs = rng.normal(size=(5000, 3)).astype(np.float32)
    t_alone, id_alone = raycaster.intersect(origins, dirs)
    assert (id_alone >= 0).mean() > 0.5 and (id_alone < 0).any()  # hits and misses
    for threads in (2, 3):
        with raycaster.threaded(threads) as rc:
            assert rc.threads == threads
            split = raycaster.cast(poses, camera)
            t, ids = raycaster.intersect(origins, dirs)
        for name in ("depth", "tri_id", "normal_world", "bary", "vertex_ids"):
            assert torch.equal(getattr(split, name), getattr(alone, name)), name
        assert np.array_equal(t, t_alone) and np.array_equal(ids, id_alone)
    assert raycaster.threads == 1
    with pytest.raises(RuntimeError), raycaster.threaded(2):  # restored on the way out of an error too
        raise RuntimeError("boom")
    assert raycaster.threads == 1
    with pytest.raises(ValueError, match="threads"), raycaster.threaded(0):
        pass


def test_moving_forward_along_the_optical_axis_shortens_the_depth_by_the_step(raycaster):
    T = axis_pose()
    delta = 7.25
    T_forward = right_perturb(T, torch.tensor([0.0, 0.0, delta, 0.0, 0.0, 0.0], dtype=F64))
    assert torch.allclose(T_forward[:3, 3], torch.tensor([0.0, 0.0, Z_CAMERA + delta], dtype=F64))
    before = raycaster.cast(T, CAMERA).depth[0]
    after = raycaster.cast(T_forward, CAMERA).depth[0]
    v, u = round(CAMERA.cy), round(CAMERA.cx)
    assert (before[v, u] - after[v, u]).item() == pytest.approx(delta, abs=1e-3)
    # The wall is parallel to the axis, so a wall pixel just sees a point delta farther along it at
    # the same depth.
    assert (before[0, 0] - after[0, 0]).abs().item() < 1e-3


def test_pickle_round_trip_gives_identical_depth(raycaster):
    clone = pickle.loads(pickle.dumps(raycaster))
    assert clone is not raycaster and clone.num_faces == raycaster.num_faces
    T = right_perturb(axis_pose(), torch.tensor([1.0, 0.5, 3.0, 0.2, -0.1, 0.3], dtype=F64))
    a, b = raycaster.cast(T, CAMERA), clone.cast(T, CAMERA)
    assert torch.equal(a.depth, b.depth) and torch.equal(a.tri_id, b.tri_id)


def test_misses_have_zero_depth_and_no_triangle(raycaster):
    # From outside, 30 mm from the axis and looking at it: rays passing the axis farther than the
    # circumradius miss, rays closer than the apothem hit (the tube's own faces, from behind).
    T = look_along(torch.tensor([0.0, -30.0, 0.0], dtype=F64), torch.tensor([0.0, 1.0, 0.0], dtype=F64))
    hits = raycaster.cast(T, CAMERA)
    d = world_rays(T, CAMERA)
    o = T[:3, 3]
    # Distance of each ray's line to the z axis, in the xy plane.
    dxy = d[..., :2]
    axis_dist = (o[0] * dxy[..., 1] - o[1] * dxy[..., 0]).abs() / torch.linalg.norm(dxy, dim=-1)
    miss = axis_dist > RADIUS * 1.001
    hit = axis_dist < RADIUS * math.cos(math.pi / SECTIONS) * 0.999
    assert miss.sum() > 100 and hit.sum() > 100
    assert (hits.tri_id[0][miss] == -1).all() and (hits.depth[0][miss] == 0).all()
    assert (hits.normal_world[0][miss] == 0).all() and not hits.valid[0][miss].any()
    assert (hits.tri_id[0][hit] >= 0).all() and (hits.depth[0][hit] > 0).all()
    # Missed pixels' points fall back to the camera centre.
    assert torch.allclose(hits.points_world(T, CAMERA)[0][miss], o.float().expand(int(miss.sum()), 3))


def test_intersect_matches_cast_and_reports_misses(raycaster):
    origins = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 50.0, 0.0]])
    directions = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -2.0], [0.0, 1.0, 0.0]])
    t, tri = raycaster.intersect(origins, directions)
    assert t[0] == pytest.approx(RADIUS, rel=1e-5)  # azimuth 0 is a vertex of the polygon
    assert t[1] == pytest.approx(50.0, rel=1e-6)  # the near cap at z = -100, direction of length 2
    assert tri[0] >= 0 and tri[1] >= 0 and tri[2] == -1 and t[2] == 0.0


def test_bad_inputs_raise(raycaster):
    with pytest.raises(ValueError):
        Raycaster(np.zeros((3, 2)), np.array([[0, 1, 2]]))
    with pytest.raises(ValueError):
        Raycaster(np.zeros((3, 3)), np.array([[0, 1, 3]]))
    with pytest.raises(ValueError):
        raycaster.cast(torch.eye(3), CAMERA)


def test_non_robust_traversal_agrees_on_the_tube_and_survives_pickling(raycaster):
    fast = Raycaster.from_mesh(tube_mesh(), robust=False)
    assert raycaster.robust and not fast.robust
    clone = pickle.loads(pickle.dumps(fast))
    assert not clone.robust
    T = axis_pose()
    a, b = raycaster.cast(T, CAMERA), clone.cast(T, CAMERA)
    assert b.valid.all()
    torch.testing.assert_close(a.depth, b.depth, rtol=1e-6, atol=0)
