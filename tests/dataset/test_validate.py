"""validate-dataset and an independent re-render from the dataset's own files."""

import argparse
import json
import shutil

import numpy as np
import pytest
import trimesh
from PIL import Image

from bronchopt.dataset.validate import add_validate_dataset_parser, validate_dataset
from bronchopt.errors import InputError
from bronchopt.geometry.camera import Camera
from bronchopt.geometry.tum import read_tum
from bronchopt.render.raycast import Raycaster


@pytest.fixture
def copy(bench_root, tmp_path):
    root = tmp_path / "ds"
    shutil.copytree(bench_root, root, copy_function=shutil.copyfile)
    return root, next(p for p in root.iterdir() if p.is_dir())


def test_depth_files_agree_with_a_render_from_the_files_alone(bench_root):
    case = next(p for p in bench_root.iterdir() if p.is_dir())
    calib = json.loads((case / "calibration.json").read_text())
    camera = Camera.from_dict(calib)
    raycaster = Raycaster.from_mesh(trimesh.load(case / "mesh.ply", process=False, force="mesh"))
    ids, T = read_tum(case / "poses.txt")
    for name, Ti in list(zip(ids, T.numpy()))[::9]:
        stored = np.asarray(Image.open(case / "depths" / f"{name}.png")).astype(np.float64) / calib["depth_scale"]
        rendered = raycaster.cast(Ti, camera).depth[0].numpy()
        assert stored.shape == (camera.height, camera.width)
        both = (stored > 0) & (rendered > 0)
        assert both.mean() > 0.99
        assert np.median(np.abs(stored[both] - rendered[both])) < 0.05


def test_a_valid_dataset_passes(bench_root):
    report = validate_dataset(bench_root, sample=10)
    assert report.ok, report.summary()
    assert report.frames_checked == 10 and report.pairs_checked > 60
    assert report.depth_median_abs_mm < 0.005 + 1e-4  # only the 0.01 mm quantisation of the PNGs
    assert report.summary().endswith(": OK")


def test_train_mode_passes_too(phantom_case, tmp_path):
    from bronchopt.dataset.writer import make_dataset
    from bronchopt.geometry.camera import DEFAULT_CAMERA

    make_dataset([phantom_case], tmp_path / "t", mode="train", camera=DEFAULT_CAMERA.resized(32, 32),
                 pairs_per_case=6, progress=False)
    report = validate_dataset(tmp_path / "t", sample=6)
    assert report.ok, report.summary()


def test_tampering_is_found(copy):
    root, case = copy
    # A depth map 0.2 mm off, an initial pose moved out of the lumen, a level that D contradicts.
    frames = [int(line.split()[0]) for line in (case / "poses.txt").read_text().splitlines()
              if not line.startswith("#")]
    depth = case / "depths" / f"{frames[0]:06d}.png"
    a = np.asarray(Image.open(depth)).astype(np.int64) + 20
    Image.fromarray(a.astype(np.uint16)).save(depth)
    lines = (case / "pairs.csv").read_text().splitlines()
    f = lines[2].split(",")
    f[6] = f"{float(f[6]) + 500.0:.6f}"
    lines[2] = ",".join(f)
    f = lines[3].split(",")
    f[2] = {"easy": "hard", "medium": "easy", "hard": "medium"}[f[2]]
    lines[3] = ",".join(f)
    (case / "pairs.csv").write_text("\n".join(lines) + "\n")
    report = validate_dataset(root, sample=len(frames))
    text = "\n".join(report.failures)
    assert not report.ok
    assert f"{depth}: median |depth - re-render| 0.2000 mm" in text
    assert f"pair {lines[2].split(',')[0]}: initial camera centre outside the lumen" in text
    assert f"pair {lines[2].split(',')[0]}: pose_distance" in text  # D no longer matches either
    assert f"pair {lines[3].split(',')[0]}: level {f[2]}" in text
    assert "dataset.json: case" in text  # the counts per level no longer match
    assert "FAILED" in report.summary()


def test_cli_verdict_and_exit(bench_root, copy, capsys):
    parser = argparse.ArgumentParser(prog="bronchopt")
    add_validate_dataset_parser(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["validate-dataset", str(bench_root), "--sample", "3"])
    args.func(args)
    assert capsys.readouterr().out.strip().endswith("OK")
    root, case = copy
    quat = (case / "poses.txt").read_text().splitlines()
    i = next(k for k, line in enumerate(quat) if not line.startswith("#"))
    f = quat[i].split()
    f[4] = f"{float(f[4]) * 1.5 + 0.1:.9f}"  # qx changed: still a rotation when normalised, but not a unit quaternion
    quat[i] = " ".join(f)
    (case / "poses.txt").write_text("\n".join(quat) + "\n")
    args = parser.parse_args(["validate-dataset", str(root), "--sample", "2"])
    with pytest.raises(InputError, match="failed"):
        args.func(args)
    assert "not of unit norm" in capsys.readouterr().out
