"""`bronchopt train all --preset tiny`: phantoms -> datasets -> every network, exports under the shipped
names that the pipeline loads, and a second call that skips every finished stage."""

from __future__ import annotations

import json

import numpy as np
import pytest

from bronchopt.cli import main
from bronchopt.dataset.reader import load_dataset
from bronchopt.register.base import Frame, check_result
from bronchopt.train.all import SHIPPED_NAMES, TRAIN_ALL_PRESETS, train_all


@pytest.mark.slow
def test_tiny_train_all_makes_every_network_and_resumes(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["train", "all", "--preset", "tiny", "--out", str(out), "--threads", "1", "--workers", "1"]) == 0
    printed = capsys.readouterr().out
    assert "trained every network" in printed
    summary = json.loads((out / "train_all.json").read_text())
    assert set(summary["weights"]) == set(SHIPPED_NAMES.values())
    assert all(size > 0 for size in summary["weights"].values())
    for stage in ("depth", "encoder", "offsetnet", "pose", "pose_mlp", "pose_untuned", "pose_mlp_untuned"):
        assert summary["stages"][stage]["seconds"] > 0
        assert (out / "runs" / stage / "loss.png").is_file()
    assert (out / "encoder_untuned.pt").is_file()
    # the validation phantom is the last seed, never in the training data
    cfg = json.loads((out / "runs" / "pose" / "config.json").read_text())
    assert [c for d in cfg["data"] for c in d["cases"]] == ["p0"] and cfg["val"][0]["cases"] == ["p1"]
    # the depth network alone also trains (and validates) on the phantoms' coarse-voxel copies, plain
    # and with segmentation noise
    cfg = json.loads((out / "runs" / "depth" / "config.json").read_text())
    assert [c for d in cfg["data"] for c in d["cases"]] == ["p0", "p0ct", "p0ctn"]
    assert [c for d in cfg["val"] for c in d["cases"]] == ["p1", "p1ct", "p1ctn"]
    import nibabel as nib
    from bronchopt.anatomy.phantom import ct_spacing_for

    for name in ("p0ct", "p0ctn"):
        ct_case = json.loads((out / "cases" / name / "case.json").read_text())
        np.testing.assert_allclose(ct_case["spacing_mm"], ct_spacing_for(0), atol=1e-4)
    # the written masks themselves (load_airway crops each to its own bounding box): the same grid, the
    # boundary roughened by a few per cent of the lumen's voxels
    plain, noisy = (np.asarray(nib.load(out / "phantoms" / f"p0{g}.nii.gz").dataobj) > 0 for g in ("ct", "ctn"))
    assert plain.shape == noisy.shape and 0 < (plain != noisy).sum() / plain.sum() < 0.1

    # the exports drive the pipeline and OffsetNet as shipped weights would
    from bronchopt.models.offsetnet import load_offsetnet
    from bronchopt.register.offsetnet import OffsetNetMethod
    from bronchopt.register.pipeline import shipped_pipeline

    ds = load_dataset(out / "data" / "p1")
    case = next(iter(ds.cases.values()))
    pair = case.pairs[0]
    frame = Frame(case=case.name, frame_id=pair.frame_id, rgb=case.image(pair.frame_id))
    for encoder in ("tuned", "untuned"):
        for head in ("poseopt", "mlp"):
            pipe = shipped_pipeline(encoder, head, refine=False, weights=out / "weights")
            res = check_result(pipe.register(frame, case.anatomy(), pair.T_init, case.camera), "bronchopt")
            assert np.isfinite(res.pose).all()
    method = OffsetNetMethod(load_offsetnet(out / "weights" / "offsetnet.pt"))
    check_result(method.register(frame, case.anatomy(), pair.T_init, case.camera), "offsetnet")

    # a second run skips every finished stage
    again = train_all(out, TRAIN_ALL_PRESETS["tiny"], threads=1, workers=1, progress=False, log=lambda _: None)
    assert again["stages"]["pose"] == summary["stages"]["pose"]
    assert again["weights"] == summary["weights"]


def test_stages_runs_only_the_named_stages(tmp_path, capsys):
    out = tmp_path / "run"
    # encoder_untuned needs no data: --stages skips the data stage and every other network
    assert main(["train", "all", "--preset", "tiny", "--out", str(out), "--threads", "1",
                 "--stages", "encoder_untuned"]) == 0
    printed = capsys.readouterr().out
    assert "1 of 8 networks" in printed and "not made yet" in printed
    summary = json.loads((out / "train_all.json").read_text())
    assert set(summary["stages"]) == {"encoder_untuned"} and not (out / "data").exists()
    assert set(summary["weights"]) == {"encoder_untuned.pt"}
    assert set(summary["missing"]) == set(SHIPPED_NAMES.values()) - {"encoder_untuned.pt"}
    assert main(["train", "all", "--preset", "tiny", "--out", str(out), "--stages", "depth,nope"]) == 2
    assert "--stages" in capsys.readouterr().err
