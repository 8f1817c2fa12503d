"""simulate-sequence: the path, the motion stays in the lumen, the tracker presets, determinism, errors."""

from __future__ import annotations

import json

import numpy as np
import pytest

from bronchopt.case import load_case
from bronchopt.cli import main
from bronchopt.errors import InputError
from bronchopt.eval.metrics import translation_error_mm
from bronchopt.sequence.io import read_sequence
from bronchopt.sequence.simulate import (MotionConfig, SequenceConfig, arclength_profile, centerline_graph,
                                         scope_path, simulate_sequence)
from bronchopt.sequence.tracker import TRACKER_PRESETS, simulate_tracker
from tests.sequence.conftest import SMALL_SEQUENCE


def test_sequence_folder_is_complete_and_in_lumen(small_sequence):
    seq = read_sequence(small_sequence)
    case = load_case(small_sequence)
    assert len(seq) == 16 and seq.gt is not None
    assert np.allclose(seq.times, np.arange(16) / 8.0)
    assert (small_sequence / "depths" / "000015.png").is_file()
    assert seq.rgb(0).shape == (64, 64, 3)
    assert case.sdf.sample(seq.gt[:, :3, 3]).max() <= -MotionConfig().margin_mm + 1e-6
    meta = json.loads((small_sequence / "sequence.json").read_text())
    assert meta["format"] == "bronchopt-sequence/1" and meta["source"] == "simulated" and meta["frames"] == 16
    assert not list(small_sequence.parent.glob(".*tmp"))
    e = translation_error_mm(seq.tracker, seq.gt)
    assert 0.5 < float(np.sqrt(np.mean(e ** 2))) < 12.0  # the em preset: a few mm


def test_same_seed_same_files(seq_case_dir, small_sequence, tmp_path):
    out = tmp_path / "again"
    simulate_sequence(seq_case_dir, out, SequenceConfig(seed=1, **SMALL_SEQUENCE), progress=False)
    for name in ("gt.txt", "tracker.txt", "frames/000007.png", "depths/000007.png"):
        assert (out / name).read_bytes() == (small_sequence / name).read_bytes(), name


def test_divergence_moves_the_frames_not_the_truth(seq_case_dir, small_sequence, tmp_path):
    out = tmp_path / "div"
    simulate_sequence(seq_case_dir, out, SequenceConfig(seed=1, divergence_mm=3.0, **SMALL_SEQUENCE), progress=False)
    a, b = read_sequence(small_sequence), read_sequence(out)
    assert np.allclose(a.gt, b.gt)
    assert not np.allclose(a.tracker, b.tracker)
    assert np.abs(a.true_depth(10) - b.true_depth(10)).max() > 0.05


def test_path_reaches_the_target(seq_case_dir):
    case = load_case(seq_case_dir)
    leaf = [b for b in case.tree.branches if not case.tree.children(b.id)][-1]
    target = leaf.points[len(leaf.points) // 2] + 0.3
    points, radius, end = scope_path(case.tree, case.sdf, target, np.random.default_rng(0))
    assert np.linalg.norm(end - target) < 3.0
    assert np.linalg.norm(points[0] - case.tree.by_id()[case.tree.root].points[0]) < 30.0
    assert np.all(np.linalg.norm(np.diff(points, axis=0), axis=1) < 0.6)
    g = centerline_graph(case.tree)
    assert g.number_of_nodes() == len(case.tree.all_points())


def test_arclength_profile_pauses_and_retracts():
    s = arclength_profile(600, 30.0, 100.0, np.random.default_rng(3),
                          MotionConfig(pauses_per_s=0.5, retractions_per_s=0.5))
    v = np.diff(s)
    assert s[0] == 0.0 and abs(s[-1] - 100.0) < 1e-6
    assert (v < 0).any() and (np.abs(v) < 1e-9).any()


def test_ideal_tracker_is_exact_and_dropouts_hold():
    P = np.tile(np.eye(4), (300, 1, 1))
    P[:, 0, 3] = np.arange(300)
    t = np.arange(300) / 10
    trace = simulate_tracker(P, t, TRACKER_PRESETS["ideal"], np.zeros(3), np.random.default_rng(0))
    assert np.allclose(trace.poses, P)
    trace = simulate_tracker(P, t, TRACKER_PRESETS["em-dropouts"], np.zeros(3), np.random.default_rng(1))
    k = np.flatnonzero(trace.dropout)
    assert len(k) > 0 and np.allclose(trace.poses[k], trace.poses[k - 1])


@pytest.mark.parametrize("bad", [dict(seconds=0.0), dict(fps=-1.0), dict(tracker="nope"), dict(divergence_mm=-1.0),
                                 dict(seconds=0.1, fps=5.0)])
def test_bad_settings(seq_case_dir, tmp_path, bad):
    cfg = {**SMALL_SEQUENCE, **bad}
    with pytest.raises(InputError):
        simulate_sequence(seq_case_dir, tmp_path / "x", SequenceConfig(seed=0, **cfg), progress=False)
    assert not (tmp_path / "x").exists()


def test_cli_refuses_a_non_empty_output(seq_case_dir, tmp_path, capsys):
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "keep.txt").write_text("x")
    assert main(["simulate-sequence", str(seq_case_dir), "--out", str(tmp_path / "out"), "--seconds", "1"]) == 2
    assert "not an empty folder" in capsys.readouterr().err
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["keep.txt"]


def test_markups_curve_thins_and_keeps_the_ends():
    from bronchopt.sequence.slicer import markups_curve

    p = np.stack([np.arange(1000.0), np.zeros(1000), np.zeros(1000)], 1)
    pts = markups_curve(p, np.arange(1000) / 30, "x", max_points=50)["markups"][0]["controlPoints"]
    assert len(pts) == 50 and pts[0]["position"][0] == 0.0 and pts[-1]["position"][0] == 999.0
    with pytest.raises(ValueError):
        markups_curve(p, np.arange(3), "x")
