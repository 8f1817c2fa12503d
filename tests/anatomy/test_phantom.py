"""The procedural phantom: Kitaoka's rules, the ranges the issue sets, its files, and the acceptance
check that the prepare step recovers its ground-truth centerline."""

from __future__ import annotations

import numpy as np
import pytest

from bronchopt.anatomy.io import load_airway, world_to_voxel
from bronchopt.anatomy.phantom import PhantomConfig, ct_resample, generate_phantom, kitaoka_angles, write_phantom
from bronchopt.anatomy.tree import AirwayTree
from bronchopt.anatomy.tree_compare import compare_trees
from bronchopt.case import prepare_case
from bronchopt.errors import InputError

SEEDS = (0, 1, 2, 3)


@pytest.fixture(scope="module")
def phantoms():
    return {s: generate_phantom(s) for s in SEEDS}


def _chord(b) -> np.ndarray:
    d = b.points[-1] - b.points[0]
    return d / np.linalg.norm(d)


def _angle(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.arccos(np.clip(a @ b, -1.0, 1.0)))


def test_same_seed_same_phantom_other_seed_other_patient(phantoms):
    again = generate_phantom(0)
    assert np.array_equal(again.mask, phantoms[0].mask)
    np.testing.assert_array_equal(again.affine, phantoms[0].affine)
    assert phantoms[0].mask.shape != phantoms[1].mask.shape or not np.array_equal(phantoms[0].mask, phantoms[1].mask)
    lengths = {s: p.tree.by_id()[p.tree.root].length for s, p in phantoms.items()}
    assert len({round(v, 3) for v in lengths.values()}) == len(SEEDS)


def test_trachea_and_depth_in_human_ranges(phantoms):
    for p in phantoms.values():
        trachea = p.tree.by_id()[p.tree.root]
        assert trachea.parent is None and trachea.generation == 0
        assert 15.0 <= 2 * np.mean(trachea.radius) <= 22.0
        assert 90.0 <= trachea.length <= 120.0
        assert max(b.generation for b in p.tree.branches) >= 6
        np.testing.assert_allclose(np.diag(p.affine)[:3], 0.5)


def test_left_right_asymmetry_of_the_main_bronchi(phantoms):
    for p in phantoms.values():
        trachea = p.tree.by_id()[p.tree.root]
        mains = p.tree.children(trachea.id)
        assert len(mains) == 2
        right, left = sorted(mains, key=lambda b: -b.points[-1, 0])  # +x is the patient's right
        axis = _chord(trachea)
        assert np.mean(right.radius) > np.mean(left.radius)
        assert right.length < left.length
        assert _angle(axis, _chord(right)) < _angle(axis, _chord(left))


def test_bifurcations_follow_kitaoka(phantoms):
    n = PhantomConfig().diameter_exponent
    checked, plane_angles = 0, []
    for p in phantoms.values():
        index = p.tree.by_id()
        for parent in p.tree.branches:
            kids = p.tree.children(parent.id)
            if not kids:
                continue
            assert len(kids) == 2, "every bifurcation is dichotomous"
            d0 = 2 * np.mean(parent.radius)
            d1, d2 = sorted(2 * np.mean(k.radius) for k in kids)
            # Flow-proportional diameters: d1^n + d2^n = d0^n (radius means carry a few % of wall noise).
            assert (d1**n + d2**n) / d0**n == pytest.approx(1.0, rel=0.12)
            for k in kids:
                np.testing.assert_allclose(k.points[0], parent.points[-1], atol=1e-6)
                assert k.generation == parent.generation + 1
            if parent.generation < 2:
                continue  # the carina and lobar branchings are given, not grown (Kitaoka does the same)
            minor, major = sorted(kids, key=lambda b: np.mean(b.radius))
            r = float(np.clip((d1 / d0) ** n, 0.05, 0.5))
            t1, t2 = kitaoka_angles(r, n)
            axis = _chord(parent)
            assert abs(_angle(axis, _chord(minor)) - t1) < np.deg2rad(12)
            assert abs(_angle(axis, _chord(major)) - t2) < np.deg2rad(12)
            # Branching plane rotated ~90 deg from the parent's own plane.
            grand = index.get(parent.parent)
            if grand is not None and parent.generation >= 3:
                plane_parent = np.cross(_chord(grand), axis)
                plane_kids = np.cross(_chord(minor), _chord(major))
                c = abs(plane_parent @ plane_kids) / np.linalg.norm(plane_parent) / np.linalg.norm(plane_kids)
                plane_angles.append(np.degrees(np.arccos(min(c, 1.0))))
            checked += 1
    assert checked > 50
    # Successive planes turn ~90 deg; a branch that did not fit was re-oriented about its parent's
    # axis (rule 7), so a minority departs from it.
    plane_angles = np.array(plane_angles)
    assert 75.0 <= np.median(plane_angles) <= 95.0
    assert np.mean(plane_angles > 60.0) >= 0.7


def test_lengths_diameters_and_stopping(phantoms):
    ratios = []
    for p in phantoms.values():
        for b in p.tree.branches:
            if b.generation >= 3:
                ratios.append(b.length / (2 * np.mean(b.radius)))
            # Bifurcation stops near the minimum diameter; nothing is drawn far below it.
            assert 2 * np.mean(b.radius) > 0.8 * PhantomConfig().min_diameter_mm
    # Kitaoka: a daughter is about three times as long as wide (shortened where space runs out).
    assert 2.0 <= np.median(ratios) <= 3.5


def test_branches_never_collide(phantoms):
    cfg = PhantomConfig()
    for p in phantoms.values():
        index = p.tree.by_id()
        for a in p.tree.branches:
            for b in p.tree.branches:
                if b.id <= a.id or b.parent == a.id or a.parent == b.id or (a.parent == b.parent):
                    continue
                # Only interior points: ends touch their neighbours at bifurcations by construction.
                pa, pb = a.points[2:-2], b.points[2:-2]
                if len(pa) == 0 or len(pb) == 0:
                    continue
                gap = np.linalg.norm(pa[:, None] - pb[None], axis=-1).min()
                assert gap > a.radius.max() + b.radius.max() - 0.5 * cfg.clearance_mm, (a.id, b.id)
        assert len(index) == len(p.tree.branches)


def test_mask_holds_the_centerline(phantoms):
    p = phantoms[0]
    ijk = np.round(world_to_voxel(p.affine, p.tree.all_points())).astype(int)
    assert p.mask[tuple(ijk.T)].all()
    # A point two radii off the trachea's axis, sideways, is tissue.
    trachea = p.tree.by_id()[p.tree.root]
    mid = trachea.points[len(trachea.points) // 2]
    side = mid + np.array([0.0, 2.0 * trachea.radius.max(), 0.0])
    assert not p.mask[tuple(np.round(world_to_voxel(p.affine, side[None])).astype(int)[0])]


def test_write_and_reload(tmp_path, phantoms):
    p = phantoms[1]
    nifti, centerline = write_phantom(p, tmp_path / "airway.nii.gz")
    assert centerline.name == "airway.centerline.json"
    airway = load_airway(nifti)
    np.testing.assert_allclose(airway.spacing, 0.5)
    tree = AirwayTree.load(centerline)
    assert len(tree.branches) == len(p.tree.branches)
    np.testing.assert_allclose(tree.all_points(), p.tree.all_points(), atol=1e-4)
    with pytest.raises(InputError):
        write_phantom(p, tmp_path / "airway.png")
    with pytest.raises(InputError):
        generate_phantom(-1)


def test_prepare_recovers_the_ground_truth_centerline(tmp_path, phantoms):
    """Acceptance: mean distance <= 1 mm, every branch of generation <= 4 found."""
    p = phantoms[0]
    nifti, _ = write_phantom(p, tmp_path / "airway.nii.gz")
    prepare_case(nifti, tmp_path / "case", log=lambda *a, **k: None)
    extracted = AirwayTree.load(tmp_path / "case" / "centerline.json")
    result = compare_trees(extracted, p.tree)
    assert result.mean_distance_mm <= 1.0
    assert result.missing(max_generation=4) == []
    found, total = result.found_by_generation[4]
    assert total == 16 and found == 16


def test_ct_resample_keeps_the_anatomy_on_coarser_anisotropic_voxels(phantoms):
    p = phantoms[2]
    ct = ct_resample(p, (0.5, 0.8, 1.0))
    np.testing.assert_allclose(np.diag(ct.affine)[:3], [0.5, 0.8, 1.0])
    np.testing.assert_allclose(ct.affine[:3, 3], p.affine[:3, 3])        # the corner voxel centre stays
    np.testing.assert_array_equal(ct.mask.shape, np.floor((np.array(p.mask.shape) - 1) * 0.5 / [0.5, 0.8, 1.0]) + 1)
    assert ct.tree is p.tree
    # the airway volume is kept to a few per cent (partial volume at one half), and the lumen around the
    # trachea's centre is still airway
    volume = lambda q: q.mask.sum() * np.prod(np.diag(q.affine)[:3])  # noqa: E731
    assert abs(volume(ct) / volume(p) - 1.0) < 0.05
    trachea = p.tree.by_id()[p.tree.root]
    ijk = np.round(world_to_voxel(ct.affine, trachea.points[5:-5])).astype(int)
    assert ct.mask[tuple(ijk.T)].all()
    # the same spacing is the same mask; a finer or a bad spacing is refused
    same = ct_resample(p, (0.5, 0.5, 0.5))
    assert (same.mask == p.mask).mean() > 0.999
    for bad in ((0.3, 0.5, 0.5), (0.5, 0.5), (0.5, float("nan"), 0.5), (0.5, 0.5, 9.0)):
        with pytest.raises(InputError):
            ct_resample(p, bad)


def test_segmentation_noise_roughens_only_the_boundary_and_keeps_one_closed_lumen(phantoms):
    from scipy import ndimage

    from bronchopt.anatomy.phantom import ct_noise_for

    p = phantoms[2]
    plain = ct_resample(p, (0.6, 0.8, 0.8))
    noisy = ct_resample(p, (0.6, 0.8, 0.8), segmentation_noise=0.2, seed=4)
    again = ct_resample(p, (0.6, 0.8, 0.8), segmentation_noise=0.2, seed=4)
    other = ct_resample(p, (0.6, 0.8, 0.8), segmentation_noise=0.2, seed=5)
    np.testing.assert_array_equal(noisy.mask, again.mask)                 # deterministic per seed
    assert (noisy.mask != other.mask).any()
    np.testing.assert_array_equal(noisy.affine, plain.affine)
    changed = noisy.mask != plain.mask
    band = ndimage.binary_dilation(plain.mask) & ~ndimage.binary_erosion(plain.mask)
    assert changed.sum() > 0.05 * band.sum()                              # the boundary moved ...
    assert not (changed & ~band).any()                                    # ... and nothing else did
    assert ndimage.label(noisy.mask)[1] == 1                              # one lumen, without holes
    np.testing.assert_array_equal(ndimage.binary_fill_holes(noisy.mask), noisy.mask)
    trachea = p.tree.by_id()[p.tree.root]
    ijk = np.round(world_to_voxel(noisy.affine, trachea.points[5:-5])).astype(int)
    assert noisy.mask[tuple(ijk.T)].all()
    for bad in (-0.1, 0.6, float("nan")):
        with pytest.raises(InputError):
            ct_resample(p, (0.6, 0.8, 0.8), segmentation_noise=bad)
    levels = [ct_noise_for(s) for s in range(30)]
    assert levels == [ct_noise_for(s) for s in range(30)] and all(0.1 <= v <= 0.3 for v in levels)
    assert len(set(levels)) > 20                                         # it varies with the seed


def test_phantom_cli_writes_a_ct_resampled_mask(tmp_path):
    from bronchopt.cli import main

    out = tmp_path / "ct.nii.gz"
    main(["phantom", "--seed", "3", "--generations", "3", "--out", str(out), "--ct-spacing", "0.6", "0.9", "0.9"])
    np.testing.assert_allclose(load_airway(out).spacing, [0.6, 0.9, 0.9], atol=1e-6)
    rough = tmp_path / "rough.nii.gz"
    main(["phantom", "--seed", "3", "--generations", "3", "--out", str(rough), "--ct-spacing", "0.6", "0.9", "0.9",
          "--segmentation-noise", "0.2"])
    a, b = load_airway(out).mask.sum(), load_airway(rough).mask.sum()
    assert a != b and abs(b / a - 1.0) < 0.1                              # a rougher, not another, airway
    assert main(["phantom", "--seed", "3", "--generations", "3", "--out", str(tmp_path / "x.nii.gz"),
                 "--segmentation-noise", "0.2"]) == 2
    assert main(["phantom", "--seed", "3", "--generations", "3", "--out", str(tmp_path / "y.nii.gz"), "--ct-spacing",
                 "0.6", "0.9", "0.9", "--segmentation-noise", "0.9"]) == 2
    assert not (tmp_path / "x.nii.gz").exists() and not (tmp_path / "y.nii.gz").exists()


def test_ct_spacing_for_is_a_clinical_voxel_size_fixed_by_the_seed():
    from bronchopt.anatomy.phantom import ct_spacing_for

    spacings = [ct_spacing_for(s) for s in range(40)]
    assert spacings == [ct_spacing_for(s) for s in range(40)]
    slice_axes = set()
    for sp in spacings:
        in_plane = [v for v in sp if sp.count(v) >= 2]           # the two equal in-plane axes
        assert len(in_plane) >= 2 and 0.6 <= in_plane[0] <= 0.95
        assert all(0.5 <= v <= 1.0 for v in sp)
        slice_axes |= {k for k, v in enumerate(sp) if sp.count(v) == 1}
    assert len(set(spacings)) == 40 and slice_axes == {0, 1, 2}  # the slice axis lands on every array axis


def _wall_distance(mask: np.ndarray, affine: np.ndarray, origin: np.ndarray, direction: np.ndarray) -> float:
    """Distance (mm) from `origin` along `direction` to the first voxel outside the mask (0.05 mm steps)."""
    inv = np.linalg.inv(affine)
    for r in np.arange(0.0, 20.0, 0.05):
        ijk = np.rint(inv[:3, :3] @ (origin + r * direction) + inv[:3, 3]).astype(int)
        if not mask[tuple(ijk)]:
            return float(r)
    raise AssertionError("no wall within 20 mm")


def test_large_airway_walls_get_rings_and_an_oval_section_and_nothing_else_changes():
    from bronchopt.anatomy.phantom import _wall_shapes

    plain_cfg = PhantomConfig(generations=2, wall_irregularity=0.0)
    cfg = PhantomConfig(generations=2, wall_irregularity=0.0, cartilage_ring_mm=1.0, large_airway_ovality=0.06)
    plain, ringed = generate_phantom(5, plain_cfg), generate_phantom(5, cfg)
    # The tree is the same; only voxels near the trachea and the main bronchi change.
    for a, b in zip(plain.tree.branches, ringed.tree.branches):
        np.testing.assert_array_equal(a.points, b.points)
        np.testing.assert_array_equal(a.radius, b.radius)
    assert plain.mask.shape == ringed.mask.shape
    changed = np.argwhere(plain.mask ^ ringed.mask)
    assert len(changed) > 1000
    world = changed * cfg.voxel_size_mm + plain.affine[:3, 3]
    large = np.concatenate([b.points for b in plain.tree.branches if b.generation <= 1])
    from scipy.spatial import cKDTree

    reach = max(b.radius.max() for b in plain.tree.branches if b.generation <= 1) * 1.2 + 1.5
    assert cKDTree(large).query(world)[0].max() < reach
    # Along the trachea's anterior wall the radius rises and falls with the drawn ring spacing and
    # about the drawn height; along its membranous posterior wall it does not.
    from bronchopt.anatomy.phantom import _Grower

    trachea = ringed.tree.by_id()[ringed.tree.root]
    shape = _wall_shapes(_Grower(5, cfg).grow(), cfg, 5)[trachea.id]
    assert 0.5 <= shape.ring_mm <= 1.0 and 3.5 <= shape.period_mm <= 5.0
    s = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(trachea.points, axis=0), axis=1))]
    keep = (s > 15.0) & (s < s[-1] - 15.0)
    anterior = np.array([0.0, 1.0, 0.0])
    front = np.array([_wall_distance(ringed.mask, ringed.affine, p, anterior) for p in trachea.points[keep]])
    back = np.array([_wall_distance(ringed.mask, ringed.affine, p, -anterior) for p in trachea.points[keep]])
    ring = ((1 + np.cos(2 * np.pi * s[keep] / shape.period_mm + shape.phase)) / 2) ** 3
    front_d, back_d = front - front.mean(), back - back.mean()
    assert np.corrcoef(front_d, -ring)[0, 1] > 0.7
    assert 0.5 * shape.ring_mm < np.ptp(np.convolve(front_d, np.ones(3) / 3, "valid")) < 2.0 * shape.ring_mm + 1.0
    assert back_d.std() < 0.5 * front_d.std()
    # Off, nothing is drawn and the mask is the round one.
    assert _wall_shapes(_Grower(5, plain_cfg).grow(), plain_cfg, 5) == {}


def test_wall_shape_settings_are_checked():
    for bad in (dict(cartilage_ring_mm=-0.1), dict(cartilage_ring_mm=3.0), dict(large_airway_ovality=0.5),
                dict(cartilage_ring_period_mm=(5.0, 3.0)), dict(cartilage_ring_period_mm=(0.5, 3.0))):
        with pytest.raises(InputError, match="PhantomConfig"):
            PhantomConfig(**bad)


def test_phantom_cli_writes_ringed_oval_large_airways(tmp_path, capsys):
    from bronchopt.cli import main

    plain, ringed = tmp_path / "a.nii.gz", tmp_path / "b.nii.gz"
    assert main(["phantom", "--seed", "3", "--generations", "2", "--out", str(plain)]) == 0
    assert main(["phantom", "--seed", "3", "--generations", "2", "--out", str(ringed), "--cartilage-rings", "1.0",
                 "--ovality", "0.08"]) == 0
    a, b = int(load_airway(plain).mask.sum()), int(load_airway(ringed).mask.sum())
    assert a != b and abs(b / a - 1.0) < 0.05                             # the same airway, another wall
    capsys.readouterr()
    assert main(["phantom", "--seed", "3", "--out", str(tmp_path / "c.nii.gz"), "--cartilage-rings", "5"]) == 2
    assert "cartilage_ring_mm" in capsys.readouterr().err and not (tmp_path / "c.nii.gz").exists()
