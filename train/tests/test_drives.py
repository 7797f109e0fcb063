"""Synthetic drives: their ground truth (K, poses, depth) is the geometry of their frames, and
the data and evaluation code read it as such."""
import numpy as np
import pytest
import torch

from ppgeo_train import drives, warp
from ppgeo_train.data import Triplets, load_sequences
from ppgeo_train.geometry import ground_truth


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    d = tmp_path_factory.mktemp("drives")
    drives.write_drives(str(d), sequences=2, frames=4, seed=3, log=lambda *_: None)
    return str(d)


def test_true_geometry_warps_each_frame_onto_the_next(folder):
    """Frame t+1 warped into frame t through t's true depth, the true K and T(t, t+1) matches
    frame t far better than frame t+1 itself does, and better than through a shifted principal
    point, no motion, the inverse motion, twice the depth or a 15 % longer focal length: the
    stored truth is the frames' own geometry, conventions included. (A focal length matters
    only through the rotation and the sideways motion, so its margin is the smallest: on a pair
    that barely turns, 0.027 against 0.021.)"""
    K_true, pose_of, depth_of = ground_truth(folder)
    seqs = load_sequences(folder)
    data = Triplets(seqs, augment=False)
    assert len(seqs) == 2 and len(data) == 2 * 2
    for i in range(len(data)):
        s, t = data.items[i]
        b = data[i]
        depth = torch.from_numpy(depth_of(seqs[s], t))[None, None]
        T = torch.from_numpy(pose_of(seqs[s], t, 1)).float()[None]

        def loss(K, T, depth=depth):
            warped = warp.warp(b["next"][None], depth, torch.from_numpy(K).float()[None], T)
            # Pixels the warp takes outside the frame are left out (border padding there).
            return float(warp.reprojection_loss(warped, b["cur"][None])[..., 20:-20, 40:-40].mean())

        identity = float(warp.reprojection_loss(b["next"][None], b["cur"][None]).mean())
        true = loss(K_true, T)
        shifted, longer = K_true.copy(), K_true.copy()
        shifted[:2, 2] += 8
        longer[:2, :2] *= 1.15
        assert true < 0.1 * identity, (i, true, identity)
        for what, wrong in (("principal point", loss(shifted, T)), ("no motion", loss(K_true, torch.eye(4)[None])),
                            ("inverse motion", loss(K_true, torch.linalg.inv(T))), ("depth", loss(K_true, T, 2 * depth))):
            assert true < 0.5 * wrong, (i, what, true, wrong)
        assert true < 0.9 * loss(longer, T), (i, true)


def test_drives_move_turn_and_pitch(folder):
    """What the drives are for: forward motion with rotations about both image axes."""
    index = drives.load_index(folder)
    assert np.allclose(index["K"], [[192, 0, 161], [0, 186, 78.5], [0, 0, 1]])
    for poses in index["poses"].values():
        for t in range(len(poses) - 1):
            T = drives.relative_pose(poses, t, 1)
            forward = -T[2, 3]  # the next camera sees this one's points nearer
            assert 0.45 < forward < 0.95
    yaw = [np.arctan2(p[0, 2], p[2, 2]) for ps in index["poses"].values() for p in ps]
    pitch = [np.arcsin(-p[1, 2]) for ps in index["poses"].values() for p in ps]
    assert np.ptp(yaw) > 0.02 and np.ptp(pitch) > 0.005


def test_known_intrinsics_replace_the_heads_and_reach_stage2(folder, tmp_path):
    """Stage 1 with a known K warps with exactly that K (the heads get no gradient), records it
    in its checkpoint, and the stage-1 module stage 2 loads uses it again."""
    from ppgeo_train.engine import TrainConfig, init_world, train
    from ppgeo_train.stage1 import Stage1, load_stage1
    known = (192.0, 186.0, 161.0, 78.5)
    data = Triplets(load_sequences(folder), size=(64, 128), augment=False)
    job = Stage1(known)
    batch = {k: v[None] for k, v in data[0].items()}
    K, _ = job.intrinsics_and_motion(batch["prev"], batch["cur"], batch["next"])
    torch.testing.assert_close(K[0], torch.tensor([[192 * 0.4, 0, 161 * 0.4], [0, 186 * 0.4, 78.5 * 0.4], [0, 0, 1]]))
    loss, _ = job(batch)
    loss.backward()
    assert all(p.grad is None for p in [*job.fl.parameters(), *job.offset.parameters()])
    cfg = TrainConfig(stage="stage1", epochs=1, max_steps=1, batch_size=1, lr=1e-4, lr_cycle_steps=10, seed=0,
                      workers=0, save_every=1, batchnorm_batches=0, log_every_s=60)
    train(Stage1(known), data, cfg, str(tmp_path), init_world("cpu"), {"intrinsics": list(known)}, log=lambda *_: None)
    again = load_stage1(str(tmp_path / "stage1.ckpt"))
    K2, _ = again.intrinsics_and_motion(batch["prev"], batch["cur"], batch["next"])
    torch.testing.assert_close(K2, K)


def test_a_prior_k_is_held_while_the_heads_learn_it_then_released(folder, tmp_path):
    """With `prior_steps`, stage 1 warps with the given K for those steps only, and meanwhile the
    heads get a gradient towards it (the prior's loss, part of the loss); from then on it warps
    with the heads' K and the prior adds nothing. The checkpoint records the prior, not a known K,
    so the stage-1 module loaded from it takes the heads' K."""
    from ppgeo_train.engine import TrainConfig, init_world, train
    from ppgeo_train.stage1 import Stage1, load_stage1
    known = (192.0, 186.0, 161.0, 78.5)
    data = Triplets(load_sequences(folder), size=(64, 128), augment=False)
    batch = {k: v[None] for k, v in data[0].items()}
    held = torch.tensor([[192 * 0.4, 0, 161 * 0.4], [0, 186 * 0.4, 78.5 * 0.4], [0, 0, 1]])
    job = Stage1(known, prior_steps=2)
    job.set_step(1)
    K, _, prior = job.intrinsics_motion_and_prior(batch["prev"], batch["cur"], batch["next"])
    torch.testing.assert_close(K[0], held)
    # The untrained heads are far from this K (fy about 107 against 186).
    assert prior > 0.05
    loss, logged = job(batch)
    assert logged["intrinsics_prior"] > 0.05
    loss.backward()
    heads = [*job.fl.parameters(), *job.offset.parameters()]
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in heads)
    job.set_step(2)
    K, _, prior = job.intrinsics_motion_and_prior(batch["prev"], batch["cur"], batch["next"])
    assert prior == 0 and (K[0] - held).abs().max() > 1
    with pytest.raises(ValueError, match="prior_steps needs"):
        Stage1(prior_steps=2)
    from ppgeo_train import cli
    with pytest.raises(SystemExit) as refused:
        cli.main(["stage1", "--data", folder, "--out", str(tmp_path / "no"), "--intrinsics-prior-steps", "5"])
    assert refused.value.code == 2
    cfg = TrainConfig(stage="stage1", epochs=1, max_steps=1, batch_size=1, lr=1e-4, lr_cycle_steps=10, seed=0,
                      workers=0, save_every=1, batchnorm_batches=0, log_every_s=60)
    meta = {"intrinsics": None, "intrinsics_prior": list(known), "intrinsics_prior_steps": 2}
    train(Stage1(known, prior_steps=2), data, cfg, str(tmp_path), init_world("cpu"), meta, log=lambda *_: None)
    loaded = load_stage1(str(tmp_path / "stage1.ckpt"))
    K2, _ = loaded.intrinsics_and_motion(batch["prev"], batch["cur"], batch["next"])
    assert loaded.known is None and (K2[0] - held).abs().max() > 1


def _angle_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))


def test_coarse_to_fine_finds_rotations_plain_descent_does_not(folder):
    """Why stage 1 has `--coarse-to-fine`: fitting only the rotation of T(0, +1) by gradient
    descent on the photometric error, with the true depth, K and translation, from no rotation.
    Where the frames turn by more than the texture's detail (over 3 degrees here), plain descent
    stays in the basin of no rotation, while the loss on blurred frames (the blur fading out)
    finds the true rotation; small rotations both find."""
    import torch.nn.functional as F
    K_true, pose_of, depth_of = ground_truth(folder)
    seqs, size = load_sequences(folder), (64, 128)
    data = Triplets(seqs, size, augment=False)
    K = torch.from_numpy(K_true).float()
    K[:2] *= 128 / 320

    def fit(b, depth, T, blur):
        aa = torch.full((1, 3), 1e-4, requires_grad=True)  # exactly 0 has no gradient
        opt = torch.optim.Adam([aa], lr=2e-3)
        for step in range(200):
            sigma = blur.sigma(step, size[1]) if blur else 0.0
            cur, nxt = (warp.gaussian_blur(b[k][None], sigma) for k in ("cur", "next"))
            moved = warp.transformation_from_parameters(aa, T[None, :3, 3])
            loss = warp.reprojection_loss(warp.warp(nxt, depth, K[None], moved), cur).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
        R = warp.rot_from_axisangle(aa.detach())[0, :3, :3].numpy()
        return _angle_deg(R.T @ T[:3, :3].numpy())

    large = 0
    for i in range(len(data)):
        s, t = data.items[i]
        T = torch.from_numpy(pose_of(seqs[s], t, 1)).float()
        depth = F.interpolate(torch.from_numpy(depth_of(seqs[s], t))[None, None], size, mode="area")
        turn = _angle_deg(T[:3, :3].numpy())
        plain, coarse = fit(data[i], depth, T, None), fit(data[i], depth, T, warp.Blur(0.03, 150))
        assert coarse < 0.2, (i, turn, coarse)
        if turn > 3:
            large += 1
            assert plain > 0.75 * turn, (i, turn, plain)
        elif turn < 2:
            assert plain < 0.2, (i, turn, plain)
    assert large >= 1  # the fixture has a turn plain descent misses


def test_once_its_blur_has_faded_the_loss_is_ppgeos(folder):
    """Stage 1 with `--coarse-to-fine` compares blurred frames at first and, from the schedule's
    last step on, computes exactly PPGeo's loss."""
    from ppgeo_train.stage1 import Stage1
    batch = {k: v[None] for k, v in Triplets(load_sequences(folder), size=(64, 128), augment=False)[0].items()}
    torch.manual_seed(0)
    plain = Stage1().eval()
    blurred = Stage1(blur=warp.Blur(0.03, 10)).eval()
    blurred.load_state_dict(plain.state_dict())
    with torch.no_grad():
        expected, _ = plain(batch)
        blurred.set_step(0)
        early, metrics = blurred(batch)
        assert metrics["blur_px"] == pytest.approx(0.03 * 128) and not torch.equal(early, expected)
        blurred.set_step(10)
        late, metrics = blurred(batch)
    assert metrics["blur_px"] == 0.0 and torch.equal(late, expected)


def test_turn_scales_the_rotation_a_frame_and_nothing_else():
    """`--turn` slows the swings: the same drive (same seed) turns about that much less a frame,
    and moves forward as far."""
    def per_frame(turn):
        poses = drives.trajectory(np.random.default_rng(5), 24, turn)
        rel = [drives.relative_pose(poses, t, 1) for t in range(len(poses) - 1)]
        return np.array([_angle_deg(T[:3, :3]) for T in rel]), np.array([-T[2, 3] for T in rel])
    (full, forward_full), (slow, forward_slow) = per_frame(1.0), per_frame(0.3)
    assert full.max() > 1.5
    assert 0.2 < slow.mean() / full.mean() < 0.4
    assert np.all((0.45 < forward_slow) & (forward_slow < 0.95))
    assert abs(forward_slow.mean() - forward_full.mean()) < 0.05
