"""The weights shipped in the package: every file loads, fits the pipeline and OffsetNet, stays within
the size budget, and the shipped `bronchopt` method registers a phantom frame out of the box."""

from __future__ import annotations

import numpy as np
import pytest

from bronchopt.dataset.reader import load_dataset
from bronchopt.dataset.writer import make_dataset
from bronchopt.register.base import Frame, check_result, make_method
from bronchopt.models.checkpoint import WEIGHTS_DIR as WEIGHTS
from bronchopt.train.all import FINE_TUNED_NAMES, SHIPPED_NAMES


def test_every_shipped_file_is_there_and_within_20_mb():
    names = set(SHIPPED_NAMES.values()) | set(FINE_TUNED_NAMES)
    sizes = {name: (WEIGHTS / name).stat().st_size for name in names}
    assert all(s > 10_000 for s in sizes.values())
    assert all((WEIGHTS / name).with_suffix(".json").is_file() for name in FINE_TUNED_NAMES)  # its record
    # the budget counts every weight file the package carries
    assert set(sizes) == {p.name for p in WEIGHTS.glob("*.pt")}
    assert sum(sizes.values()) <= 20 * 2 ** 20


def test_shipped_heads_fit_their_encoders():
    from bronchopt.models.encoder import load_encoder
    from bronchopt.models.pose_head import load_pose_head

    for enc_name, heads in (("encoder.pt", ("pose_net.pt", "pose_mlp.pt")),
                            ("encoder_untuned.pt", ("pose_net_untuned.pt", "pose_mlp_untuned.pt"))):
        enc = load_encoder(WEIGHTS / enc_name)
        for head_name in heads:
            head, size = load_pose_head(WEIGHTS / head_name)
            assert head.config.feature_dim == enc.config.dim and size % enc.config.patch_size == 0


@pytest.fixture(scope="module")
def bench(small_case_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("shipped_bench") / "bench"
    make_dataset([small_case_dir], out, mode="benchmark", seed=4, workers=1, progress=False, pairs_per_case=2)
    return load_dataset(out)


@pytest.mark.parametrize("name", ["bronchopt", "bronchopt-mlp-diffrend", "bronchopt-untuned-no-diffrend", "offsetnet"])
def test_shipped_methods_register_a_phantom_frame(bench, name):
    case = next(iter(bench.cases.values()))
    pair = bench.pairs()[0]
    frame = Frame(case=case.name, frame_id=pair.frame_id, rgb=case.image(pair.frame_id))
    res = check_result(make_method(name).register(frame, case.anatomy(), pair.T_init, case.camera), name)
    np.testing.assert_allclose(res.trajectory[0], pair.T_init, atol=1e-12)
    if name == "bronchopt-untuned-no-diffrend" and res.confidence == 0.0:
        # the untuned pose head's steps alone may fit the frame's depth too poorly for the verifier's
        # evidence gate (`VerifierConfig.max_score`): then T_init is kept, and it must be exactly T_init
        np.testing.assert_array_equal(res.pose, pair.T_init)
        return
    assert not np.allclose(res.pose, pair.T_init)
