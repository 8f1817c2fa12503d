"""The diffrend methods through `bronchopt evaluate` on a tiny phantom benchmark."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from bronchopt.dataset.reader import load_dataset
from bronchopt.dataset.writer import make_dataset
from bronchopt.eval.harness import evaluate
from bronchopt.register.base import Frame, available_methods, make_method, register_method
from bronchopt.register.diffrend import DiffRendMethod
from bronchopt.register.refiner import RefinerConfig

FAST = RefinerConfig(sizes=(24, 48), steps=(6, 3), start_angles_rad=(0.3,), keep_starts=1)


def shading_depth(rgb: torch.Tensor) -> torch.Tensor:
    """A stand-in estimator: with the light at the camera, brightness falls as 1 / depth^2."""
    gray = rgb.mean(1, keepdim=True)
    gray = torch.nn.functional.avg_pool2d(gray, 5, 1, 2)[:, 0]
    return 1.0 / torch.sqrt(gray + 1e-3)


@pytest.fixture(scope="module")
def bench(small_case_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("diffrend_bench") / "bench"
    make_dataset([small_case_dir], out, mode="benchmark", seed=2, workers=1, progress=False, pairs_per_case=8)
    return out


def test_methods_are_registered_and_load_nothing_until_used():
    assert {"diffrend", "diffrend-best", "diffrend-oracle"} <= set(available_methods())
    paper, best, oracle = (make_method(n) for n in ("diffrend", "diffrend-best", "diffrend-oracle"))
    assert paper.config == RefinerConfig.paper() and best.config == RefinerConfig.search()
    # the oracle's true depth has no power law to remove: the same search without the contrast fit
    assert best.config.contrast_fit > 0 and oracle.config == RefinerConfig.search(contrast_fit=0.0)
    assert not paper.needs_true_depth and not best.needs_true_depth and oracle.needs_true_depth
    assert paper.depth._estimator is None and best.depth._estimator is None


def test_a_missing_depth_network_is_an_input_error(bench, tmp_path, monkeypatch):
    from bronchopt.errors import InputError
    from bronchopt.models import depth_net

    monkeypatch.setattr(depth_net, "SHIPPED_CHECKPOINT", tmp_path / "missing.pt")
    ds = load_dataset(bench)
    case = next(iter(ds.cases.values()))
    pair = ds.pairs()[0]
    frame = Frame(case=case.name, frame_id=pair.frame_id, rgb=case.image(pair.frame_id))
    with pytest.raises(InputError, match="depth-network checkpoint"):
        make_method("diffrend-best").register(frame, case.anatomy(), pair.T_init, case.camera)


def test_per_case_state_is_built_once_and_timings_are_reported(bench):
    ds = load_dataset(bench)
    case = next(iter(ds.cases.values()))
    method = DiffRendMethod(FAST, depth="estimate", estimator=shading_depth)
    results = []
    for pair in ds.pairs()[:2]:
        frame = Frame(case=case.name, frame_id=pair.frame_id, rgb=case.image(pair.frame_id))
        results.append(method.register(frame, case.anatomy(), pair.T_init, case.camera))
    assert len(method._parts) == 1
    assert results[0].timings["setup_s"] > 0 and results[1].timings["setup_s"] == 0
    assert {"depth_s", "cast_s", "optimise_s", "select_s", "refine_s", "verify_s"} <= set(results[1].timings)
    assert all(0.0 <= r.confidence <= 1.0 for r in results)
    np.testing.assert_allclose(results[0].trajectory[0], ds.pairs()[0].T_init, atol=1e-12)
    with pytest.raises(ValueError, match="true depth"):
        DiffRendMethod(FAST, depth="oracle").register(frame, case.anatomy(), pair.T_init, case.camera)


def test_methods_run_through_evaluate(bench, tmp_path):
    init = evaluate(bench, "init", tmp_path / "init", figures=0, progress=False)["levels"]["all"]
    # The built-in oracle in a process pool (workers build their own method instances).
    oracle = evaluate(bench, "diffrend-oracle", tmp_path / "oracle", workers=2, figures=0,
                      progress=False)["levels"]["all"]
    assert oracle["n"] == init["n"] == 8
    # With the true depth the refiner must beat the initial poses clearly.
    assert oracle["all_pairs"]["trans_err_mm"]["mean"] < 0.7 * init["all_pairs"]["trans_err_mm"]["mean"]
    assert oracle["all_pairs"]["rot_err_rad"]["mean"] < 0.7 * init["all_pairs"]["rot_err_rad"]["mean"]
    # The estimated-depth methods, with a stand-in estimator (registered here, so in this process only).
    register_method("diffrend-best-shading-test", lambda: DiffRendMethod(FAST, estimator=shading_depth))
    register_method("diffrend-paper-shading-test",
                    lambda: DiffRendMethod(RefinerConfig.paper(sizes=(64,), repeats=1), estimator=shading_depth))
    for name in ("diffrend-best-shading-test", "diffrend-paper-shading-test"):
        s = evaluate(bench, name, tmp_path / name, figures=0, progress=False)
        on_disk = json.loads((tmp_path / name / "summary.json").read_text())
        assert on_disk["method"] == name and s["levels"]["all"]["n"] == 8
        assert np.isfinite(s["levels"]["all"]["all_pairs"]["trans_err_mm"]["mean"])
