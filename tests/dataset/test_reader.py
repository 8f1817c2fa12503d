"""load_dataset: the API, the recomputed levels, and an InputError naming file (and line) per defect."""

import json
import re
import shutil

import numpy as np
import pytest

from bronchopt.dataset.reader import BenchmarkDataset, Pair, load_dataset
from bronchopt.dataset.sampling import LEVELS, level_of, pose_distance_np
from bronchopt.errors import InputError
from bronchopt.geometry.camera import Camera


@pytest.fixture(scope="module")
def ds(bench_root) -> BenchmarkDataset:
    return load_dataset(bench_root)


@pytest.fixture
def copy(bench_root, tmp_path):
    """A private copy of the benchmark dataset (files copied, never linked) and its case folder."""
    root = tmp_path / "ds"
    shutil.copytree(bench_root, root, copy_function=shutil.copyfile)
    case = next(p for p in root.iterdir() if p.is_dir())
    return root, case


def test_api(ds, bench_root, phantom_case):
    assert ds.root == bench_root and ds.meta["format"] == "bronchopt-dataset/1" and ds.mode == "benchmark"
    assert list(ds.cases) == [phantom_case.name]
    case = ds.cases[phantom_case.name]
    assert isinstance(case.camera, Camera) and (case.camera.width, case.camera.height) == (128, 128)
    pairs = ds.pairs()
    assert len(pairs) == ds.meta["counts"]["total"] == len(case.pairs) == len(case.poses)
    p = pairs[0]
    assert isinstance(p, Pair) and p.case == case.name and p.level in LEVELS
    assert p.T_init.shape == (4, 4) and p.T_init.dtype == np.float64 and not p.T_init.flags.writeable
    T = case.poses[p.frame_id]
    assert T.shape == (4, 4) and T.dtype == np.float64
    rgb, depth = case.image(p.frame_id), case.depth(p.frame_id)
    assert rgb.shape == (128, 128, 3) and rgb.dtype == np.uint8 and rgb.max() > 50
    assert depth.shape == (128, 128) and depth.dtype == np.float32 and (depth > 0).all()
    anatomy = case.anatomy()
    assert anatomy is case.anatomy() and len(anatomy.mesh.faces) > 1000
    with pytest.raises(KeyError):
        case.image(10**6)


def test_pair_rows_match_the_files(ds, bench_root):
    case = next(iter(ds.cases.values()))
    rows = (case.dir / "pairs.csv").read_text().splitlines()[1:]
    for p, row in zip(case.pairs, rows):
        f = row.split(",")
        expected = (int(f[0]), int(f[1]), f[2], int(f[4]), int(f[5]))
        assert (p.pair_id, p.frame_id, p.level, p.branch_id, p.generation) == expected
        assert np.allclose(p.T_init[:3, 3], [float(x) for x in f[6:9]])


def test_recomputed_distance_matches_pose_distance_and_level(ds):
    for p in ds.pairs():
        T_gt = ds.cases[p.case].poses[p.frame_id]
        d = pose_distance_np(T_gt, p.T_init)
        assert abs(d - p.pose_distance) < 1e-6
        assert level_of(d) == p.level
        rot = np.arccos(np.clip((np.trace(T_gt[:3, :3].T @ p.T_init[:3, :3]) - 1) / 2, -1, 1))
        assert abs(rot + 0.1 * np.linalg.norm(T_gt[:3, 3] - p.T_init[:3, 3]) - d) < 1e-6  # the definition itself


def test_every_initial_camera_centre_is_in_the_lumen(ds):
    for case in ds.cases.values():
        sdf = case.anatomy().sdf
        assert (sdf.sample(np.stack([p.T_init[:3, 3] for p in case.pairs])) < 0).all()


def _rewrite(path, edit):
    path.write_text(edit(path.read_text()))


def _data_line(path, index):
    """1-based line number of the index-th non-comment line."""
    lines = path.read_text().splitlines()
    return [n for n, line in enumerate(lines, start=1) if line and not line.startswith("#")][index]


def test_missing_frame_png(copy):
    root, case = copy
    victim = sorted((case / "images").iterdir())[3]
    victim.unlink()
    with pytest.raises(InputError, match=re.escape(str(victim))):
        load_dataset(root)


def test_nan_pose_row(copy):
    root, case = copy
    path = case / "poses.txt"
    line = _data_line(path, 5)
    lines = path.read_text().splitlines()
    f = lines[line - 1].split()
    lines[line - 1] = " ".join(f[:2] + ["nan"] + f[3:])
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(InputError, match=rf"{re.escape(str(path))} line {line}\b.*NaN"):
        load_dataset(root)


@pytest.mark.parametrize("column, value, message", [
    (9, "nan", "NaN"), (1, "999999", "unknown frame id 999999"), (2, "trivial", "unknown level 'trivial'"),
    (6, "x", "must be numbers"),
])
def test_bad_pair_row(copy, column, value, message):
    root, case = copy
    path = case / "pairs.csv"
    lines = path.read_text().splitlines()
    f = lines[7].split(",")
    f[column] = value
    lines[7] = ",".join(f)
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(InputError, match=rf"{re.escape(str(path))} line 8: .*{re.escape(message)}"):
        load_dataset(root)


def test_malformed_header_and_short_row(copy):
    root, case = copy
    path = case / "pairs.csv"
    _rewrite(path, lambda t: t.replace("pose_distance", "D", 1))
    with pytest.raises(InputError, match=rf"{re.escape(str(path))} line 1: header"):
        load_dataset(root)
    _rewrite(path, lambda t: t.replace(",D,", ",pose_distance,", 1).rsplit(",", 1)[0] + "\n")
    with pytest.raises(InputError, match=rf"line \d+: 12 fields, expected 13"):
        load_dataset(root)


def test_corrupt_png(copy):
    root, case = copy
    ds = load_dataset(root)
    frame, other = list(ds.cases[case.name].poses)[:2]
    path = case / "images" / f"{frame:06d}.png"
    path.write_bytes(path.read_bytes()[:100])
    with pytest.raises(InputError, match=rf"{re.escape(str(path))}: corrupt"):
        ds.cases[case.name].image(frame)
    depth = case / "depths" / f"{frame:06d}.png"
    shutil.copyfile(case / "images" / f"{other:06d}.png", depth)  # RGB where a depth map belongs
    with pytest.raises(InputError, match=rf"{re.escape(str(depth))}: a depth PNG must be one 16-bit channel"):
        ds.cases[case.name].depth(frame)


def test_wrong_version_and_missing_files(copy):
    root, case = copy
    meta_path = root / "dataset.json"
    meta = json.loads(meta_path.read_text())
    meta_path.write_text(json.dumps({**meta, "format": "bronchopt-dataset/2"}))
    with pytest.raises(InputError, match=rf"{re.escape(str(meta_path))}: format is 'bronchopt-dataset/2'"):
        load_dataset(root)
    meta_path.write_text(json.dumps(meta))
    (case / "sdf.npz").unlink()
    with pytest.raises(InputError, match=rf"{re.escape(str(case / 'sdf.npz'))}: missing case file"):
        load_dataset(root)
    meta_path.unlink()
    with pytest.raises(InputError, match="dataset.json: missing"):
        load_dataset(root)
    (root / "dataset.json").write_text("{")
    with pytest.raises(InputError, match="not valid JSON"):
        load_dataset(root)
