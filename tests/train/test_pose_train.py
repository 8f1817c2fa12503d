"""Pose-network training (`train/pose.py`) and the MLP ablation head: cached features, the loss going
down, a zero MLP head, iterate_features against iterate, the run end to end, and input errors."""

from __future__ import annotations

import json

import pytest
import torch

from bronchopt.dataset.reader import load_dataset
from bronchopt.errors import InputError
from bronchopt.geometry.camera import DEFAULT_CAMERA
from bronchopt.images import resize_rgb
from bronchopt.images import rgb_to_input
from bronchopt.models.encoder import BronchoEncoder, EncoderConfig, save_encoder
from bronchopt.models.pose_mlp import PoseMLP, PoseMLPConfig
from bronchopt.models.pose_head import load_pose_head
from bronchopt.models.pose_net import FeatureLoop, PoseNet, PoseNetConfig
from bronchopt.provenance import sha256_file
from bronchopt.train.loop import TrainConfig
from bronchopt.train.pose import PoseFeaturePairs, PoseTask, PoseTaskConfig, train_pose

torch.set_num_threads(1)

ENC = EncoderConfig(patch_size=8, dim=32, depth=1, heads=2)
NET = PoseNetConfig(feature_dim=32, dim=32, heads=2, fuser_layers=1, head_layers=1)
MLP = PoseMLPConfig(feature_dim=32, grid=4, hidden=32)


def _task(head: str = "poseopt", render_size: int = 40) -> PoseTaskConfig:
    return PoseTaskConfig(head=head, net=NET, mlp=MLP, size=32, render_size=render_size)


@pytest.fixture(scope="module")
def encoder_file(tmp_path_factory):
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("enc") / "enc.pt"
    save_encoder(BronchoEncoder(ENC), path)
    return path


@pytest.fixture(scope="module")
def pairs(tiny_depth_data, encoder_file):
    from bronchopt.models.encoder import load_encoder

    ds = load_dataset(tiny_depth_data)
    return PoseFeaturePairs([ds], [None], load_encoder(encoder_file), size=32, render_size=40, progress=False)


def test_cached_items_have_the_documented_shapes(pairs):
    item = pairs[0]
    assert len(pairs) == 24
    assert item["F_I"].shape == item["F_d"].shape == (32, 4, 4) and item["F_I"].dtype == torch.float16
    assert item["depth_init"].shape == (32, 32) and (item["depth_init"] > 0).float().mean() > 0.5
    assert item["depth_gt"].shape == (40, 40) and (item["depth_gt"] > 0).float().mean() > 0.5
    assert item["T_gt"].dtype == torch.float64 and not torch.equal(item["T_gt"], item["T_init"])
    assert pairs.feature_camera == DEFAULT_CAMERA.resized(64, 64).resized(32, 32)


@pytest.mark.parametrize("head", ["poseopt", "mlp"])
def test_training_steps_lower_the_loss_on_a_fixed_batch(pairs, head):
    task_config = _task(head)
    task = PoseTask(task_config, pairs.feature_camera, pairs.renderers, pairs.render_camera)
    batch = torch.utils.data.default_collate([pairs[i] for i in range(8)])
    torch.manual_seed(1)
    net = FeatureLoop(task_config.build())
    opt = torch.optim.AdamW(net.parameters(), lr=3e-3)
    first = None
    for _ in range(15):
        out = task.loss(net, batch, None)
        first = float(out.loss.detach()) if first is None else first
        opt.zero_grad()
        out.loss.backward()
        opt.step()
    last = float(task.loss(net, batch, None).loss.detach())
    assert torch.isfinite(torch.tensor(last)) and last < 0.9 * first
    assert set(out.metrics) >= {"trans_mm", "rot_rad", "render"}


def test_the_render_term_carries_a_gradient_to_the_head(pairs):
    task = PoseTask(_task(), pairs.feature_camera, pairs.renderers, pairs.render_camera)
    batch = torch.utils.data.default_collate([pairs[i] for i in range(4)])
    torch.manual_seed(2)
    net = PoseNet(NET)
    poses = net.iterate_features(batch["F_I"].float(), batch["F_d"].float(), batch["depth_init"], batch["T_init"],
                                 pairs.feature_camera).poses
    depth = task._render(poses, batch["case"])
    assert depth.shape == (NET.steps, 4, 40, 40)
    (1.0 - depth.mean()).backward()
    assert net.delta_head.weight.grad is not None and net.delta_head.weight.grad.abs().sum() > 0


def test_mlp_head_with_zero_output_returns_the_input_pose(pairs):
    net = PoseMLP(MLP)
    with torch.no_grad():
        net.delta_head.weight.zero_()
    batch = torch.utils.data.default_collate([pairs[i] for i in range(3)])
    it = net.iterate_features(batch["F_I"].float(), batch["F_d"].float(), batch["depth_init"], batch["T_init"],
                              pairs.feature_camera)
    assert it.poses.shape == (1, 3, 4, 4)  # single shot by default
    assert torch.equal(it.pose, batch["T_init"])


def test_iterate_features_equals_iterate_with_the_same_depth(pairs, encoder_file):
    from bronchopt.models.encoder import load_encoder

    enc = load_encoder(encoder_file)
    ds = load_dataset(pairs.pairs[0][0].root)
    torch.manual_seed(3)
    net = PoseNet(NET).eval()
    with torch.no_grad():
        net.delta_head.weight.normal_(std=0.1)
    batch = torch.utils.data.default_collate([pairs[i] for i in range(2)])
    rgb = torch.stack([torch.from_numpy(ds.cases[c].image(p.frame_id)).permute(2, 0, 1).float() / 255
                       for _, c, p in pairs.pairs[:2]])
    rgb = resize_rgb(rgb, 32)
    depth = batch["depth_init"].double()
    with torch.no_grad():
        a = net.iterate(enc, rgb, batch["T_init"], lambda T, cam: depth, pairs.feature_camera)
        F_I = enc(rgb_to_input(rgb)).features
        b = net.iterate_features(F_I, batch["F_d"].float(), depth, batch["T_init"], pairs.feature_camera)
    # the cached F_d is float16, so the two agree to that precision
    assert torch.allclose(a.poses, b.poses, atol=1e-3)
    assert not torch.allclose(a.pose, batch["T_init"], atol=1e-3)


def test_train_pose_end_to_end_exports_a_loadable_head(tiny_depth_data, encoder_file, tmp_path):
    for head in ("poseopt", "mlp"):
        out = tmp_path / head
        meta = train_pose([tiny_depth_data], out, encoder_file, train_config=TrainConfig(epochs=1, batch_size=8),
                          task_config=_task(head), progress=False)
        assert meta["head"] == head and meta["parameters"] > 0
        net, size = load_pose_head(out / "pose_net.pt")
        assert size == 32 and isinstance(net, PoseNet if head == "poseopt" else PoseMLP)
        assert (out / "loss.png").is_file() and (out / "pose_net.json").is_file()
        # provenance.json: the config, the encoder's and the dataset's hashes, the code version
        (call,) = json.loads((out / "provenance.json").read_text())["calls"]
        assert call["config"] == json.loads((out / "config.json").read_text()) and call["resumed"] is False
        assert call["weights"] == {str(encoder_file.resolve()): sha256_file(encoder_file)}
        assert call["datasets"] == [{"path": str((tiny_depth_data / "dataset.json").resolve()),
                                     "sha256": sha256_file(tiny_depth_data / "dataset.json")}]
        assert call["code"]["bronchopt"] and "torch" in call["code"]


def test_input_errors(tiny_depth_data, encoder_file, tmp_path):
    with pytest.raises(InputError, match="feature"):
        train_pose([tiny_depth_data], tmp_path / "a", encoder_file,
                   task_config=PoseTaskConfig(net=PoseNetConfig(feature_dim=64, dim=32, heads=2), size=32,
                                              render_size=40), progress=False)
    with pytest.raises(InputError, match="MS-SSIM"):
        PoseTaskConfig(render_size=16)
    with pytest.raises(InputError, match="no such"):
        train_pose([tmp_path / "missing"], tmp_path / "b", encoder_file, progress=False)
    with pytest.raises(InputError):
        load_pose_head(tmp_path / "nothing.pt")


def test_still_copies_start_at_the_truth_with_its_depth(tiny_depth_data, encoder_file):
    from bronchopt.geometry.se3 import rotation_angle, translation_distance
    from bronchopt.images import resize_depth
    from bronchopt.models.encoder import load_encoder

    ds = load_dataset(tiny_depth_data)
    still = PoseTaskConfig(net=NET, mlp=MLP, size=32, render_size=40, still_share=0.5, still_jitter=0.5)
    p = PoseFeaturePairs([ds], [None], load_encoder(encoder_file), size=32, render_size=40, progress=False,
                         still=still, seed=0)
    assert len(p) == 24 + 12 and int(p.still.sum()) == 12 and not p.still[:24].any()
    gap_t = translation_distance(p.T_init, p.T_gt)
    gap_r = rotation_angle(p.T_init[:, :3, :3], p.T_gt[:, :3, :3])
    same = torch.tensor([torch.equal(a, b) for a, b in zip(p.T_init, p.T_gt)])
    assert not same[:24].any()  # the dataset's own pairs are perturbed
    exact = p.still & same
    jittered = p.still & ~exact
    assert exact.sum() >= 1 and jittered.sum() >= 1
    assert (gap_t[jittered] <= 0.3 * 3 ** 0.5 + 1e-9).all() and (gap_r[jittered] <= 0.015 * 3 ** 0.5 + 1e-9).all()
    for i in torch.nonzero(p.still).squeeze(1).tolist():
        _, name, pair = p.pairs[i]
        case = ds.cases[name]
        true_depth = resize_depth(torch.from_numpy(case.depth(pair.frame_id)), 32).half()
        if exact[i]:  # the frame's own true depth
            assert torch.equal(p.depth_init[i], true_depth)
        else:  # cast at the tiny perturbation: close to the truth's depth, not equal to it
            valid = (p.depth_init[i] > 0) & (true_depth > 0)
            assert valid.float().mean() > 0.5 and not torch.equal(p.depth_init[i], true_depth)
            rel = (p.depth_init[i][valid].float() / true_depth[valid].float()).log().abs().median()
            assert rel < 0.2
    # the frame (its features) is the pair's own
    src = {id(pr): j for j, (_, _, pr) in enumerate(p.pairs[:24])}
    i = int(torch.nonzero(p.still)[0])
    assert torch.equal(p.F_I[i], p.F_I[src[id(p.pairs[i][2])]])
    with pytest.raises(InputError, match="still_share"):
        PoseTaskConfig(still_share=1.5)


def test_train_pose_with_still_copies_runs(tiny_depth_data, encoder_file, tmp_path):
    task = PoseTaskConfig(net=NET, mlp=MLP, size=32, render_size=40, still_share=0.25)
    meta = train_pose([tiny_depth_data], tmp_path / "still", encoder_file,
                      train_config=TrainConfig(epochs=1, batch_size=8), task_config=task, progress=False)
    assert meta["config"]["pairs"]["train_still"] > 0 and meta["config"]["pose"]["still_share"] == 0.25
    assert (tmp_path / "still" / "pose_net.pt").is_file()
