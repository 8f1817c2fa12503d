"""simulate -> track end to end on a small phantom, the outputs, an independent ATE, and that the method never
reads the true depth or the ground truth."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from bronchopt.cli import main
from bronchopt.images import write_depth_png
from bronchopt.sequence.cli import track_sequence
from bronchopt.sequence.io import read_video


@pytest.fixture(scope="module")
def tracked(small_sequence, tmp_path_factory):
    out = tmp_path_factory.mktemp("track") / "out"
    return out, track_sequence(small_sequence, "track-refiner", out, progress=False)


def _tum_xyz(path) -> tuple[np.ndarray, np.ndarray]:
    """Plain parse of a TUM file, independent of bronchopt's reader: (t, xyz)."""
    a = np.loadtxt(path, comments="#")
    return a[:, 0], a[:, 1:4]


def test_outputs_and_the_correction(tracked, small_sequence):
    out, s = tracked
    for name in ("poses.txt", "frames.csv", "summary.json", "summary.md", "overlay.mp4", "trajectory.png",
                 "errors.png"):
        assert (out / name).is_file(), name
    assert s["frames"] == 16 and s["method"] == "track-refiner"
    assert s["corrected"]["ate_mm"]["rmse"] < s["tracker"]["ate_mm"]["rmse"]
    assert s["corrected"]["in_lumen"] == 1.0
    assert s["depth_agreement"]["corrected"]["si"] < s["depth_agreement"]["tracker"]["si"]
    assert s["provenance"]["dataset"]["sha256"]
    lines = (out / "frames.csv").read_text().splitlines()
    assert len(lines) == 17 and lines[0].startswith("frame,t,confidence,accepted,anchored")
    frames, _ = read_video(out / "overlay.mp4")
    assert len(frames) == 16 and frames[0].shape == (64, 128, 3)


def test_ate_agrees_with_an_independent_computation(tracked, small_sequence):
    """What `evo_ape tum gt.txt poses.txt` computes (no alignment, translation part), from the files alone."""
    out, s = tracked
    t_gt, gt = _tum_xyz(small_sequence / "gt.txt")
    t_est, est = _tum_xyz(out / "poses.txt")
    assert np.allclose(t_gt, t_est)
    rmse = float(np.sqrt(np.mean(np.sum((est - gt) ** 2, axis=1))))
    assert abs(rmse - s["corrected"]["ate_mm"]["rmse"]) < 1e-3


def test_evo_ape_agrees_with_the_summary(tracked, small_sequence):
    """`evo_ape tum gt.txt poses.txt` (translation part, no alignment; evo's Python API, the test extra)
    reproduces summary.json's ATE to 1e-3 mm."""
    pytest.importorskip("evo", reason="evo is not installed (the test extra: pip install -e '.[test]')")
    from evo.core import metrics, sync
    from evo.tools import file_interface

    out, s = tracked
    ref = file_interface.read_tum_trajectory_file(str(small_sequence / "gt.txt"))
    est = file_interface.read_tum_trajectory_file(str(out / "poses.txt"))
    ref, est = sync.associate_trajectories(ref, est)
    assert est.num_poses == s["frames"]
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref, est))
    for stat, key in ((metrics.StatisticsType.rmse, "rmse"), (metrics.StatisticsType.mean, "mean"),
                      (metrics.StatisticsType.max, "max")):
        assert abs(ape.get_statistic(stat) - s["corrected"]["ate_mm"][key]) < 1e-3, key


def test_scrambled_depths_and_truth_give_identical_poses(tracked, small_sequence, tmp_path):
    seq = tmp_path / "scrambled"
    shutil.copytree(small_sequence, seq)
    rng = np.random.default_rng(0)
    for p in (seq / "depths").iterdir():
        write_depth_png(p, rng.uniform(1, 50, size=(64, 64)))
    text = (seq / "gt.txt").read_text().splitlines()
    body = [ln.split() for ln in text if not ln.startswith("#")]
    (seq / "gt.txt").write_text("\n".join(" ".join([b[0]] + [f"{float(v) + 3.0:.6f}" for v in b[1:4]] + b[4:])
                                          for b in body) + "\n")
    out = tmp_path / "out"
    s = track_sequence(seq, "track-refiner", out, progress=False)
    assert (out / "poses.txt").read_text() == (tracked[0] / "poses.txt").read_text()
    assert s["corrected"]["ate_mm"]["rmse"] != tracked[1]["corrected"]["ate_mm"]["rmse"]


def test_compare_and_cli_errors(tracked, small_sequence, tmp_path, capsys):
    out, _ = tracked
    assert main(["track", "--compare", str(out), str(out), "--out", str(tmp_path / "cmp.md")]) == 0
    table = (tmp_path / "cmp.md").read_text()
    assert table.count("track-refiner") == 2
    assert main(["track", "--compare", str(tmp_path)]) == 2
    assert "summary.json is missing" in capsys.readouterr().err
    assert main(["track", str(tmp_path / "nope"), "--out", str(tmp_path / "o")]) == 2
    assert main(["track", str(small_sequence), "--out", str(tmp_path / "o2"), "--method", "no-such-method"]) == 2
    assert "Unknown method" in capsys.readouterr().err
    assert not (tmp_path / "o").exists() and not (tmp_path / "o2").exists()
    assert json.loads((out / "summary.json").read_text())["format"] == "bronchopt-track/1"


def test_slicer_curves(tracked, small_sequence):
    out, _ = tracked
    m = json.loads((out / "corrected.mrk.json").read_text())
    curve = m["markups"][0]
    assert m["@schema"].endswith("markups-schema-v1.0.3.json#")
    assert curve["type"] == "Curve" and curve["coordinateSystem"] == "RAS" and curve["coordinateUnits"] == "mm"
    _, est = _tum_xyz(out / "poses.txt")
    assert len(curve["controlPoints"]) == 16
    assert np.allclose(curve["controlPoints"][-1]["position"], est[-1], atol=1e-3)
    assert (out / "tracker.mrk.json").is_file() and (out / "gt.mrk.json").is_file()


def test_track_refiner_offers_its_verifier_as_the_judge(small_sequence):
    from bronchopt.register.base import Frame
    from bronchopt.register.tracking import track_refiner
    from bronchopt.sequence.io import read_sequence

    seq = read_sequence(small_sequence)
    case = seq.case()
    m = track_refiner()
    assert m.judge() is None  # no frame yet
    k = len(seq) // 2
    r = m.register(Frame(case=case.name, frame_id=k, rgb=seq.rgb(k)), case, seq.tracker[k], seq.camera)
    judge = m.judge()
    parts, _ = m.parts_for(case)
    ev = parts.verifier.evidence(m.depth(Frame(case=case.name, frame_id=k, rgb=seq.rgb(k)), seq.camera),
                                 seq.tracker[k], Frame(case=case.name, frame_id=k, rgb=seq.rgb(k)))
    poses = np.stack([r.pose, seq.tracker[k]])
    assert np.allclose(judge(poses), parts.verifier.score(poses, ev, seq.camera))
    blank = np.zeros_like(seq.rgb(k))
    m.register(Frame(case=case.name, frame_id=k, rgb=blank), case, seq.tracker[k], seq.camera)
    assert m.judge() is None  # a frame with no evidence offers no judge
