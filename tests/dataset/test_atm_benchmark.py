"""Acceptance on the real ATM'22 case 001: its benchmark has every level and is defined by its files
alone (needs ../shared; skipped with a reason otherwise)."""

import numpy as np

from bronchopt.dataset.reader import load_dataset
from bronchopt.dataset.sampling import LEVELS
from bronchopt.dataset.validate import validate_dataset
from bronchopt.dataset.writer import make_dataset
from bronchopt.eval.metrics import rotation_error_rad, translation_error_mm


def test_atm_benchmark_has_all_levels_and_re_renders_from_its_files(atm_prepared, tmp_path):
    case_dir, _, _ = atm_prepared
    meta = make_dataset([case_dir], tmp_path / "bench", mode="benchmark", seed=0, workers=2, progress=False)
    assert all(meta["counts"][level] > 0 for level in LEVELS)
    assert sum(meta["counts"][level] for level in LEVELS) > 300  # every 5 mm over ~300 branches

    ds = load_dataset(tmp_path / "bench")
    pairs = ds.pairs()
    case = ds.cases[pairs[0].case]
    T_init = np.stack([p.T_init for p in pairs])
    T_gt = np.stack([case.poses[p.frame_id] for p in pairs])
    assert (case.anatomy().sdf.sample(T_init[:, :3, 3]) < 0).all()
    # Harder levels are further from the truth.
    means = [np.mean([translation_error_mm(a, b) + 10 * rotation_error_rad(a, b)
                      for a, b, p in zip(T_init, T_gt, pairs) if p.level == level]) for level in LEVELS]
    assert means[0] < means[1] < means[2]

    report = validate_dataset(tmp_path / "bench", sample=12)
    assert report.ok, report.summary()
