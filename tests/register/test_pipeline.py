"""The nested BronchOpt pipeline with random weights on a tiny phantom benchmark: the loop's structure
(k rounds of i head steps, then the refiner), the ablation switches, the paper preset end to end, and
the shipped methods' registration."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from bronchopt.dataset.reader import load_dataset
from bronchopt.dataset.writer import make_dataset
from bronchopt.geometry.camera import DEFAULT_CAMERA
from bronchopt.models.encoder import BronchoEncoder, EncoderConfig
from bronchopt.models.pose_mlp import PoseMLP, PoseMLPConfig
from bronchopt.models.pose_net import PoseNet, PoseNetConfig
from bronchopt.register.base import Frame, available_methods, check_result
from bronchopt.register.diffrend import DiffRendMethod
from bronchopt.register.pipeline import BronchOptPipeline, PipelineConfig
from bronchopt.register.refiner import RefinerConfig
from bronchopt.register.verify import Evidence, VerifierConfig
from tests.register.test_diffrend import shading_depth

torch.set_num_threads(1)

ENC = EncoderConfig(patch_size=8, dim=32, depth=1, heads=2)
FAST_REFINER = RefinerConfig(start_angles_rad=(), keep_starts=0, sizes=(24, 48), steps=(2, 1))


@pytest.fixture(scope="module")
def bench(small_case_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("pipeline_bench") / "bench"
    make_dataset([small_case_dir], out, mode="benchmark", seed=3, workers=1, progress=False, pairs_per_case=3,
                 camera=DEFAULT_CAMERA.resized(64, 64))
    return load_dataset(out)


def _frames(ds):
    case = next(iter(ds.cases.values()))
    for pair in ds.pairs():
        yield Frame(case=case.name, frame_id=pair.frame_id, rgb=case.image(pair.frame_id)), case, pair


def _random(head_kind: str, seed: int = 0):
    torch.manual_seed(seed)
    enc = BronchoEncoder(ENC)
    if head_kind == "mlp":
        head = PoseMLP(PoseMLPConfig(feature_dim=32, grid=4, hidden=32))
    else:
        head = PoseNet(PoseNetConfig(feature_dim=32, dim=32, heads=2, fuser_layers=1, head_layers=1))
    with torch.no_grad():  # visible updates, so that every round moves the pose
        head.delta_head.weight.normal_(std=0.05)
    return enc, head


@pytest.mark.parametrize("head_kind,refine", [("poseopt", True), ("poseopt", False), ("mlp", True)])
def test_the_loop_keeps_every_pose_and_the_timings(bench, head_kind, refine):
    enc, head = _random(head_kind)
    config = PipelineConfig(rounds=2, refine=refine, refiner=FAST_REFINER)
    pipe = BronchOptPipeline(enc, head, 32, config, estimator=shading_depth)
    frame, case, pair = next(_frames(bench))
    res = check_result(pipe.register(frame, case.anatomy(), pair.T_init, case.camera), "bronchopt")
    np.testing.assert_allclose(res.trajectory[0], pair.T_init, atol=1e-12)
    np.testing.assert_allclose(res.trajectory[-1], res.pose)
    steps = head.config.steps
    if refine:
        assert len(res.trajectory) > 1 + 2 * steps
        assert res.timings["refine_s"] > 0
    else:
        assert len(res.trajectory) in (1 + 2 * steps, 2 + 2 * steps)
        assert "refine_s" not in res.timings
    for stage in ("render_s", "pose_s", "encode_frame_s", "depth_s", "verify_s"):
        assert res.timings[stage] > 0
    assert 0.0 <= res.confidence <= 1.0
    # the verifier chose: the result scores no worse than T_init
    parts, _ = pipe.parts_for(case.anatomy())
    evidence = Evidence(shading_depth(torch.from_numpy(frame.rgb).permute(2, 0, 1)[None].float() / 255)[0],
                        pair.T_init, frame.rgb)
    s = parts.verifier.score(np.stack([pair.T_init, res.pose]), evidence, case.camera)
    assert s[1] <= s[0]


def _oracle_frame(bench):
    frame, case, pair = next(_frames(bench))
    return Frame(frame.case, frame.frame_id, frame.rgb, true_depth=case.depth(pair.frame_id)), case, pair


def test_the_loop_returns_T_init_when_every_candidate_scores_worse(bench):
    """From the true pose with the true depth, every head step scores worse: the loop must stay."""
    enc, head = _random("poseopt", seed=1)
    with torch.no_grad():
        head.delta_head.weight.normal_(std=0.5)  # wild steps
    frame, case, pair = _oracle_frame(bench)
    T_true = case.poses[pair.frame_id]
    pipe = BronchOptPipeline(enc, head, 32, PipelineConfig(rounds=2, refine=False, depth="oracle"))
    res = pipe.register(frame, case.anatomy(), T_true, case.camera)
    assert len(res.trajectory) > 1  # the head did propose steps
    assert not np.allclose(res.trajectory[1], T_true, atol=1e-3)
    np.testing.assert_array_equal(res.pose, T_true)
    assert res.confidence == 0.0


@pytest.mark.parametrize("value", [0, 128, 255])
def test_a_blank_frame_returns_T_init_with_no_confidence(bench, value):
    enc, head = _random("poseopt", seed=2)
    frame, case, pair = next(_frames(bench))
    blank = Frame(frame.case, frame.frame_id, np.full_like(frame.rgb, value))
    pipe = BronchOptPipeline(enc, head, 32, PipelineConfig(refiner=FAST_REFINER), estimator=shading_depth)
    res = pipe.register(blank, case.anatomy(), pair.T_init, case.camera)
    np.testing.assert_array_equal(res.pose, pair.T_init)
    assert res.confidence == 0.0


def test_paper_preset_runs_end_to_end_with_random_weights(bench):
    torch.manual_seed(0)
    enc = BronchoEncoder(EncoderConfig.preset("vits16"))
    head = PoseNet(PoseNetConfig.preset("paper"))
    config = PipelineConfig.paper(refiner=RefinerConfig.paper(repeats=1, sizes=(64,)))
    assert config.rounds == 3 and config.pose_steps == 3 and config.refiner.steps == (3,)
    pipe = BronchOptPipeline(enc, head, 224, config, estimator=shading_depth)
    frame, case, pair = next(_frames(bench))
    res = check_result(pipe.register(frame, case.anatomy(), pair.T_init, case.camera), "bronchopt-paper")
    # 1 initial + 3 rounds x (3 head steps + 3 refiner steps)
    assert len(res.trajectory) >= 1 + 3 * 3


def test_bad_settings_are_errors():
    enc, head = _random("poseopt")
    with pytest.raises(ValueError, match="patch size"):
        BronchOptPipeline(enc, head, 30)
    with pytest.raises(ValueError):
        PipelineConfig(rounds=0)


def test_every_table_3_method_is_registered():
    names = set(available_methods())
    assert {"bronchopt", "bronchopt-no-diffrend", "bronchopt-mlp-diffrend", "bronchopt-mlp", "bronchopt-untuned",
            "bronchopt-untuned-no-diffrend", "bronchopt-untuned-mlp-diffrend", "bronchopt-untuned-mlp",
            "offsetnet"} <= names


def test_overlap_gives_the_same_registration_on_a_second_thread(bench):
    # the depth estimate and the hypotheses beside the encoder and the head: the same poses to the bit
    enc, head = _random("poseopt")
    results = {}
    for overlap in (False, True):
        pipe = BronchOptPipeline(enc, head, 32, PipelineConfig(refiner=FAST_REFINER, overlap=overlap),
                                 estimator=shading_depth)
        results[overlap] = [pipe.register(f, c.anatomy(), p.T_init, c.camera) for f, c, p in _frames(bench)]
    for a, b in zip(results[False], results[True]):
        assert np.array_equal(a.pose, b.pose) and a.confidence == b.confidence
        assert np.array_equal(a.trajectory, b.trajectory)
    assert all("wait_s" in r.timings and r.timings["hypotheses_s"] > 0 for r in results[True])
    # a blank frame keeps T_init with the overlap too
    frame, case, pair = next(_frames(bench))
    blank = Frame(case=frame.case, frame_id=frame.frame_id, rgb=np.zeros_like(frame.rgb))
    res = pipe.register(blank, case.anatomy(), pair.T_init, case.camera)
    assert np.array_equal(res.pose, pair.T_init) and res.confidence == 0.0


class _FixedHead(torch.nn.Module):
    """A pose head that proposes one fixed pose, whatever the frame."""

    def __init__(self, T: np.ndarray) -> None:
        super().__init__()
        self.T = torch.tensor(np.array(T), dtype=torch.float64)
        self.config = SimpleNamespace(steps=1)

    def iterate_features(self, F_I, F_d, d_k, T, camera, steps=None):
        return SimpleNamespace(poses=[self.T[None]])


def test_anchor_current_adds_the_heads_proposal_to_the_starts_of_diffrend(bench):
    """`anchor="current", other_start=True`: the refiner is anchored at T_init and the head's step is
    one more start.
    A proposal at the truth wins; a proposal beyond the refiner's trust region is dropped, and the
    registration is then exactly `DiffRendMethod`'s from the same starts."""
    enc, _ = _random("poseopt")
    frame, case, pair = _oracle_frame(bench)
    T_true, anatomy = case.poses[pair.frame_id], case.anatomy()
    # without the polish, which `DiffRendMethod` does not run
    config = PipelineConfig(refiner=FAST_REFINER, depth="oracle", hypotheses=None, anchor="current", other_start=True,
                            polish=None)
    res = BronchOptPipeline(enc, _FixedHead(T_true), 32, config).register(frame, anatomy, pair.T_init, case.camera)
    assert np.linalg.norm(res.pose[:3, 3] - T_true[:3, 3]) < 0.05

    trust = FAST_REFINER.with_(max_translation_mm=2.0)
    away = pair.T_init.copy()
    away[:3, 3] += 5.0 * (pair.T_init[:3, 3] - T_true[:3, 3]) / np.linalg.norm(pair.T_init[:3, 3] - T_true[:3, 3])
    ungated = VerifierConfig(max_score=float("inf"))
    results = {}
    for anchor in ("current", "head"):
        pipe = BronchOptPipeline(enc, _FixedHead(away), 32, config.with_(refiner=trust, anchor=anchor, verifier=ungated))
        results[anchor] = pipe.register(frame, anatomy, pair.T_init, case.camera)
    alone = DiffRendMethod(trust, depth="oracle", verifier=ungated).register(frame, anatomy, pair.T_init, case.camera)
    np.testing.assert_array_equal(results["current"].pose, alone.pose)
    assert not np.allclose(alone.pose, pair.T_init)  # the refiner did move
    # anchored at the head's step (the paper's loop), the trust region is still the tracker's bound
    # around T_init: the refiner's chain from the head's step, 5 mm out, cannot leave it, and
    # nothing beyond 2 mm of T_init is chosen
    for T in results["head"].trajectory[1:]:
        if np.linalg.norm(T[:3, 3] - away[:3, 3]) > 1e-9:  # the head's proposal itself, as proposed
            assert np.linalg.norm(T[:3, 3] - pair.T_init[:3, 3]) <= 2.0 + 1e-9
    assert np.linalg.norm(results["head"].pose[:3, 3] - pair.T_init[:3, 3]) <= 2.0 + 1e-9


@pytest.mark.parametrize("anchor", ["head", "current"])
def test_other_start_joins_the_refiners_starts(bench, anchor):
    """With `other_start` the pose the refiner is not anchored at is its second start (FAST_REFINER
    has no rotation starts and keeps every start): T_init for `head`, the head's step for `current`."""
    enc, _ = _random("poseopt")
    frame, case, pair = _oracle_frame(bench)
    step = case.poses[pair.frame_id]
    config = PipelineConfig(refiner=FAST_REFINER, depth="oracle", hypotheses=None, anchor=anchor, other_start=True)
    res = BronchOptPipeline(enc, _FixedHead(step), 32, config).register(frame, case.anatomy(), pair.T_init,
                                                                        case.camera)
    np.testing.assert_array_equal(res.trajectory[1], step)  # the head's proposal
    np.testing.assert_array_equal(res.trajectory[2], pair.T_init if anchor == "head" else step)
    alone = BronchOptPipeline(enc, _FixedHead(step), 32, config.with_(other_start=False))
    assert not np.array_equal(alone.register(frame, case.anatomy(), pair.T_init, case.camera).trajectory[2],
                              res.trajectory[2])


def test_anchor_is_checked():
    with pytest.raises(ValueError, match="anchor"):
        PipelineConfig(anchor="tracker")


def test_shipped_pipeline_takes_a_depth_estimator(bench, monkeypatch):
    """`shipped_pipeline(estimator=...)` registers with that estimator instead of the packaged one (how
    `benchmarks/candidates.py` judges a depth network with `bronchopt`)."""
    import bronchopt.models.encoder as encoder_mod
    import bronchopt.models.pose_head as head_mod
    from bronchopt.register.pipeline import shipped_pipeline

    enc, head = _random("poseopt")
    monkeypatch.setattr(encoder_mod, "load_encoder", lambda path: enc)
    monkeypatch.setattr(head_mod, "load_pose_head", lambda path: (head, 32))
    calls = []

    def estimator(rgb):
        calls.append(tuple(rgb.shape))
        return shading_depth(rgb)

    pipe = shipped_pipeline(refiner=FAST_REFINER, hypotheses=None, estimator=estimator)
    frame, case, pair = next(_frames(bench))
    check_result(pipe.register(frame, case.anatomy(), pair.T_init, case.camera), "bronchopt")
    assert calls and calls[0][:2] == (1, 3)


def test_shipped_poseopt_methods_take_two_head_steps_and_the_mlp_its_single_shot(bench, monkeypatch):
    """`POSEOPT_STEPS` (2, chosen on phantoms in session 14) reaches every shipped PoseOpt method, a
    caller's `pose_steps` still wins, and the MLP head keeps its own single shot."""
    import bronchopt.models.encoder as encoder_mod
    import bronchopt.models.pose_head as head_mod
    from bronchopt.register.pipeline import POSEOPT_STEPS, VARIANTS, shipped_pipeline

    enc, head = _random("poseopt")
    assert POSEOPT_STEPS == 2 and head.config.steps != POSEOPT_STEPS  # not the training unroll
    made = []  # the number of poses each call of the head returned
    iterate = head.iterate_features

    def spy(*args, **kwargs):
        it = iterate(*args, **kwargs)
        made.append(len(it.poses))
        return it

    monkeypatch.setattr(head, "iterate_features", spy)
    monkeypatch.setattr(encoder_mod, "load_encoder", lambda path: enc)
    monkeypatch.setattr(head_mod, "load_pose_head", lambda path: (head, 32))
    frame, case, pair = next(_frames(bench))
    for kwargs, steps in (({}, POSEOPT_STEPS), ({"pose_steps": 1}, 1)):
        made.clear()
        pipe = shipped_pipeline(refine=False, estimator=shading_depth, **kwargs)
        res = pipe.register(frame, case.anatomy(), pair.T_init, case.camera)
        assert made == [steps] and len(res.trajectory) >= 1 + steps
    assert all(shipped_pipeline(**{**kw, "estimator": shading_depth}).config.pose_steps == POSEOPT_STEPS
               for kw in VARIANTS.values() if kw["head"] == "poseopt")
    _, mlp = _random("mlp")
    monkeypatch.setattr(head_mod, "load_pose_head", lambda path: (mlp, 32))
    assert shipped_pipeline(head="mlp", refine=False).config.pose_steps is None


def test_only_the_pipeline_reads_depth_with_the_router():
    """Since session 21 the pipeline methods (`bronchopt` and its Table-3 rows) estimate depth with the
    router to the many-looks network, which keeps the shipped network on masked frames; `diffrend-best`,
    the oracle, the paper's loop and the tracking refiner keep the shipped network alone."""
    from bronchopt.models.depth_net import DepthRouter
    from bronchopt.register.diffrend import variant
    from bronchopt.register.pipeline import variant as pipeline_variant
    from bronchopt.register.tracking import track_refiner

    for name in ("bronchopt", "bronchopt-mlp-diffrend", "bronchopt-untuned-no-diffrend"):
        method = pipeline_variant(name)
        assert method.config.depth_net == "looks" and method.depth.packaged == "looks"
    assert PipelineConfig.paper().depth_net == "shading"
    for other in (variant("diffrend-best"), variant("diffrend-oracle"), track_refiner()):
        assert other.depth.packaged == "shading"
    with pytest.raises(ValueError):
        PipelineConfig(depth_net="other")
    # the estimator it loads on first use
    from bronchopt.register.diffrend import DepthSource

    source = DepthSource("estimate", packaged="looks")
    frame = Frame(case="c", frame_id=0, rgb=np.full((40, 40, 3), 120, np.uint8))
    d = source(frame, DEFAULT_CAMERA.resized(40, 40))
    assert isinstance(source._estimator, DepthRouter) and source._estimator.keep_masked
    assert d.shape == (40, 40) and bool((d > 0).all())
    with pytest.raises(ValueError):
        DepthSource("estimate", packaged="other")


def _consensus_pipeline(monkeypatch, ends, **config):
    """A pipeline with random networks and a router keeping masked frames, whose `_register` returns
    `ends[reading]` (a pose) for each depth reading: "shipped" (its own), "routed" (the router with
    masked frames routed too), "filled" (the primary on the filled frame). Returns (pipeline, calls);
    `calls.masks` holds the `fov_mask` of the frame each call got."""
    from bronchopt.models.depth_net import DepthNet, DepthNetConfig, DepthNetEstimator, DepthRouter, SurroundFilled
    from bronchopt.register.base import RegistrationResult

    small = DepthNetConfig(size=32, channels=(4, 8, 8), head_channels=4)
    torch.manual_seed(0)
    router = DepthRouter(DepthNetEstimator(DepthNet(small).eval()), DepthNetEstimator(DepthNet(small).eval()), 0.02,
                         keep_masked=True)
    enc, head = _random("poseopt")
    pipe = BronchOptPipeline(enc, head, 32, PipelineConfig(**config), estimator=router)
    calls = _Calls()

    def fake(frame, case, T_init, camera, depth):
        est = depth.estimator()
        name = ("shipped" if est is router else "filled" if isinstance(est, SurroundFilled)
                else "routed" if isinstance(est, DepthRouter) and not est.keep_masked else "?")
        calls.append(name)
        calls.masks.append(frame.fov_mask)
        pose = ends[name]
        return RegistrationResult(pose=pose.copy(), trajectory=np.stack([T_init, pose]), timings={"refine_s": 1.0},
                                  confidence=0.9, score=0.001)

    monkeypatch.setattr(pipe, "_register", fake)
    return pipe, calls


class _Calls(list):
    """The readings `_consensus_pipeline`'s registrations were called with, in order, and their frames' masks."""

    def __init__(self) -> None:
        super().__init__()
        self.masks = []


def _shifted(mm=0.0, rad=0.0):
    T = np.eye(4)
    T[:3, 3] = (mm, 0.0, 0.0)
    c, s = np.cos(rad), np.sin(rad)
    T[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    return T


def test_a_masked_frame_keeps_a_pose_only_where_two_depth_readings_agree_on_it(monkeypatch):
    """`PipelineConfig.masked="consensus"` (session 22): a frame with a scope's black surround is
    registered with the router's many-looks reading and with the shipped network's reading of the
    filled frame; the first pose stands only where both moved and ended within 1.5 mm and 0.1 rad."""
    from bronchopt.images import fov_disc

    T0 = np.eye(4)
    plain = (np.random.default_rng(0).random((32, 32, 3)) * 200 + 40).astype(np.uint8)
    masked = plain.copy()
    masked[~fov_disc(32, 32, 15.5, 15.5, 14.0)] = 0
    cam = DEFAULT_CAMERA.resized(32, 32)
    case = SimpleNamespace(root="c")

    def run(rgb, **ends):
        pipe, calls = _consensus_pipeline(monkeypatch, {"shipped": _shifted(9.0), **ends})
        return pipe.register(Frame(case="c", frame_id=0, rgb=rgb), case, T0, cam), calls

    a = _shifted(3.0, 0.2)
    # a frame without a mask: the shipped reading, once
    r, calls = run(plain, routed=a, filled=a)
    assert calls == ["shipped"] and np.allclose(r.pose, _shifted(9.0))
    # both moved and agree: the many-looks reading's pose, with both registrations' time
    r, calls = run(masked, routed=a, filled=_shifted(3.0 + 1.4, 0.2 + 0.09))
    assert calls == ["routed", "filled"] and np.array_equal(r.pose, a)
    assert r.timings["refine_s"] == 2.0 and r.confidence == 0.9
    # they part in translation, or in rotation: T_init, confidence 0, the trajectory ends there
    for other in (_shifted(3.0 + 1.6, 0.2), _shifted(3.0, 0.2 + 0.11)):
        r, calls = run(masked, routed=a, filled=other)
        assert calls == ["routed", "filled"] and np.array_equal(r.pose, T0)
        assert r.confidence == 0.0 and np.array_equal(r.trajectory[-1], T0)
        check_result(r, "bronchopt")
    # the second reading keeps T_init: T_init
    r, _ = run(masked, routed=a, filled=T0)
    assert np.array_equal(r.pose, T0)
    # the first keeps T_init: T_init, and the second is not run
    r, calls = run(masked, routed=T0, filled=a)
    assert calls == ["routed"] and np.array_equal(r.pose, T0)
    # `keep`: the shipped reading, as before session 22
    pipe, calls = _consensus_pipeline(monkeypatch, {"shipped": _shifted(9.0)}, masked="keep")
    pipe.register(Frame(case="c", frame_id=0, rgb=masked), case, T0, cam)
    assert calls == ["shipped"]
    with pytest.raises(ValueError):
        PipelineConfig(consensus_mm=-1.0)
    with pytest.raises(ValueError):
        PipelineConfig(masked="other")


def test_the_filled_frames_registration_scores_inside_the_detected_field_of_view(monkeypatch):
    """`PipelineConfig.consensus_fov` (session 23): with `detect` (the default) the second registration
    of a masked frame gets the frame with the detected field of view as its `fov_mask`, the first the
    frame as it came; with `off` both get it as it came; a frame's own mask is never replaced."""
    from bronchopt.images import detect_fov_mask, fov_disc

    T0, cam, case = np.eye(4), DEFAULT_CAMERA.resized(32, 32), SimpleNamespace(root="c")
    rgb = (np.random.default_rng(1).random((32, 32, 3)) * 200 + 40).astype(np.uint8)
    rgb[~fov_disc(32, 32, 15.5, 15.5, 13.0)] = 0
    detected = detect_fov_mask(rgb)
    assert detected is not None and not detected.all()
    a = _shifted(3.0, 0.2)
    assert PipelineConfig().consensus_fov == "detect"
    pipe, calls = _consensus_pipeline(monkeypatch, {"shipped": _shifted(9.0), "routed": a, "filled": a})
    r = pipe.register(Frame(case="c", frame_id=0, rgb=rgb), case, T0, cam)
    assert calls == ["routed", "filled"] and np.array_equal(r.pose, a)
    assert calls.masks[0] is None and np.array_equal(calls.masks[1], detected)
    pipe, calls = _consensus_pipeline(monkeypatch, {"shipped": _shifted(9.0), "routed": a, "filled": a},
                                      consensus_fov="off")
    pipe.register(Frame(case="c", frame_id=0, rgb=rgb), case, T0, cam)
    assert calls == ["routed", "filled"] and calls.masks == [None, None]
    own = fov_disc(32, 32, 15.5, 15.5, 10.0)
    pipe, calls = _consensus_pipeline(monkeypatch, {"shipped": _shifted(9.0), "routed": a, "filled": a})
    pipe.register(Frame(case="c", frame_id=0, rgb=rgb, fov_mask=own), case, T0, cam)
    assert all(m is own for m in calls.masks) and len(calls.masks) == 2
    with pytest.raises(ValueError):
        PipelineConfig(consensus_fov="inside")


def test_the_consensus_needs_a_router_that_keeps_masked_frames():
    """Only `bronchopt`'s kind of estimator has two readings of a masked frame: another estimator, the
    oracle and the paper's loop keep their one reading; the readings share the router's networks."""
    from bronchopt.models.depth_net import DepthNet, DepthNetConfig, DepthNetEstimator, DepthRouter, SurroundFilled

    small = DepthNetConfig(size=32, channels=(4, 8, 8), head_channels=4)
    primary, secondary = DepthNetEstimator(DepthNet(small).eval()), DepthNetEstimator(DepthNet(small).eval())
    enc, head = _random("poseopt")
    readings = BronchOptPipeline(enc, head, 32, PipelineConfig(),
                                 estimator=DepthRouter(primary, secondary, 0.02, keep_masked=True))._masked_readings()
    routed, filled = (r.estimator() for r in readings)
    assert isinstance(routed, DepthRouter) and not routed.keep_masked and routed.max_distance == 0.02
    assert routed.primary is primary and routed.secondary is secondary
    assert isinstance(filled, SurroundFilled) and filled.primary is primary
    for est, cfg in ((primary, PipelineConfig()), (DepthRouter(primary, secondary, 0.02), PipelineConfig()),
                     (DepthRouter(primary, secondary, 0.02, keep_masked=True), PipelineConfig(depth="oracle")),
                     (DepthRouter(primary, secondary, 0.02, keep_masked=True), PipelineConfig(masked="keep"))):
        assert BronchOptPipeline(enc, head, 32, cfg, estimator=est)._masked_readings() == ()
    assert PipelineConfig.paper().masked == "keep" and PipelineConfig().masked == "consensus"


def test_a_masked_frame_runs_both_registrations_end_to_end_and_the_case_gate_reads_the_methods_depth(bench,
                                                                                                    monkeypatch):
    """The consensus with real (random) networks on a phantom frame given a scope's black surround:
    both readings register, the result is a valid answer, and the case's gate is calibrated with the
    method's own depth source whichever reading registers."""
    from bronchopt.images import fov_disc
    from bronchopt.models.depth_net import DepthNet, DepthNetConfig, DepthNetEstimator, DepthRouter
    from bronchopt.register.diffrend import CaseParts

    small = DepthNetConfig(size=32, channels=(4, 8, 8), head_channels=4)
    torch.manual_seed(3)
    router = DepthRouter(DepthNetEstimator(DepthNet(small).eval()), DepthNetEstimator(DepthNet(small).eval()), 0.0,
                         keep_masked=True)
    enc, head = _random("poseopt")
    no_gate = VerifierConfig(max_score=float("inf"))  # random networks fit nothing: let the first reading move
    pipe = BronchOptPipeline(enc, head, 32, PipelineConfig(refiner=FAST_REFINER, polish=None, verifier=no_gate),
                             estimator=router)
    seen = []
    real = CaseParts.calibrate_gate
    monkeypatch.setattr(CaseParts, "calibrate_gate", lambda self, case, depth, camera: seen.append(depth) or
                        real(self, case, depth, camera))
    readings = []
    real_register = pipe._register
    monkeypatch.setattr(pipe, "_register", lambda *a: readings.append(a[-1]) or real_register(*a))
    frame, case, pair = next(_frames(bench))
    rgb = frame.rgb.copy()
    h, w = rgb.shape[:2]
    rgb[~fov_disc(h, w, (w - 1) / 2, (h - 1) / 2, 0.4 * min(h, w))] = 0
    res = check_result(pipe.register(Frame(frame.case, frame.frame_id, rgb), case.anatomy(), pair.T_init,
                                     case.camera), "bronchopt")
    assert readings == list(pipe._masked_readings())  # the many-looks reading, then the filled frame's
    assert len(seen) == 2 and all(d is pipe.depth for d in seen)
    np.testing.assert_allclose(res.trajectory[0], pair.T_init, atol=1e-12)
    assert not np.array_equal(res.pose, pair.T_init) or res.confidence == 0.0  # kept T_init: they parted
