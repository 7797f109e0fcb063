"""The training loop: a resumed run continues exactly; two processes (gloo) on a global batch
train as one process does on it."""
import copy
import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch
from PIL import Image

from ppgeo_export.untrained import smooth_images
from ppgeo_train.data import Triplets, load_sequences
from ppgeo_train.engine import TrainConfig, TrainError, World, global_batches, train
from ppgeo_train.stage1 import Stage1

WORKER = os.path.join(os.path.dirname(__file__), "ddp_worker.py")
ONE = World(0, 1, torch.device("cpu"))


@pytest.fixture(scope="module")
def frames(tmp_path_factory):
    """12 camera frames of a smooth random scene drifting right: a sequence with motion."""
    d = tmp_path_factory.mktemp("frames")
    scene = smooth_images(torch.Generator().manual_seed(0), 1, 3, 180, 420)[0]
    for t in range(12):
        u8 = (scene[:, :, 8 * t:8 * t + 320].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
        Image.fromarray(u8).save(d / f"{t:03d}.png")
    return str(d)


def _run(frames, out, steps, seed=0):
    torch.manual_seed(seed)
    job = Stage1()
    data = Triplets(load_sequences(frames), (64, 128), augment=True, seed=0)
    cfg = TrainConfig(stage="stage1", epochs=10, max_steps=steps, batch_size=2, lr_cycle_steps=2, log_every_s=1e9)
    train(job, data, cfg, str(out), ONE, {"test": "resume"}, log=lambda s: None)
    return job


def _losses(out):
    with open(os.path.join(out, "losses.jsonl")) as f:
        return [json.loads(line) for line in f]


def test_resume_continues_bit_identically(frames, tmp_path):
    straight = _run(frames, tmp_path / "straight", 6)
    _run(frames, tmp_path / "resumed", 3)        # stops after 3 steps (epoch 0 of 5 batches)
    resumed = _run(frames, tmp_path / "resumed", 6)  # the same command, continued
    for k, v in straight.state_dict().items():
        assert torch.equal(v, resumed.state_dict()[k]), k
    a, b = _losses(tmp_path / "straight"), _losses(tmp_path / "resumed")
    assert [r["step"] for r in b] == list(range(1, 7))
    assert [r["loss"] for r in a] == [r["loss"] for r in b]
    assert a[-1]["loss"] < a[0]["loss"]
    assert os.path.isfile(tmp_path / "resumed" / "loss.png")


def test_a_finished_run_run_again_leaves_its_checkpoints(frames, tmp_path):
    out = tmp_path / "run"
    _run(frames, out, 3)
    ckpt = out / "stage1.ckpt"
    before = (ckpt.read_bytes(), ckpt.stat().st_mtime_ns)
    said = []
    torch.manual_seed(0)
    data = Triplets(load_sequences(frames), (64, 128), augment=True, seed=0)
    cfg = TrainConfig(stage="stage1", epochs=10, max_steps=3, batch_size=2, lr_cycle_steps=2, log_every_s=1e9)
    last = train(Stage1(), data, cfg, str(out), ONE, {"test": "resume"}, log=said.append)
    assert any("finished at step 3" in s for s in said), said
    assert (ckpt.read_bytes(), ckpt.stat().st_mtime_ns) == before
    assert last["loss"] == _losses(out)[-1]["loss"]
    # without done.json the same command writes them again, with the same bytes
    os.remove(out / "done.json")
    _run(frames, out, 3)
    assert ckpt.stat().st_mtime_ns != before[1]
    assert ckpt.read_bytes() == before[0]
    assert json.loads((out / "done.json").read_text())["step"] == 3


def test_resume_with_another_configuration_is_refused(frames, tmp_path):
    _run(frames, tmp_path / "run", 1)
    torch.manual_seed(0)
    data = Triplets(load_sequences(frames), (64, 128), augment=True, seed=0)
    cfg = TrainConfig(stage="stage1", epochs=10, max_steps=2, batch_size=2, lr=3e-4)
    with pytest.raises(TrainError, match="another configuration"):
        train(Stage1(), data, cfg, str(tmp_path / "run"), ONE, {"test": "resume"}, log=lambda s: None)


def test_two_gloo_processes_match_one_on_the_same_global_batch(frames, tmp_path):
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    torchrun = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2"]
    steps = "3"
    subprocess.run([sys.executable, WORKER, frames, str(tmp_path / "one"), steps], check=True, env=env, timeout=600)
    subprocess.run(torchrun + [WORKER, frames, str(tmp_path / "two"), steps], check=True, env=env, timeout=600)
    r0 = torch.load(tmp_path / "two" / "rank0.pt")
    r1 = torch.load(tmp_path / "two" / "rank1.pt")
    one = torch.load(tmp_path / "one" / "rank0.pt")
    # Float summation order differs (partial sums all-reduced). Adam divides each gradient by
    # its own magnitude, so an element whose gradient is rounding noise moves by up to the
    # learning rate either way: a bound on every element, and most must agree to float noise.
    lr_bound = 2 * 1e-4 * int(steps)
    close = total = 0
    for k in one:
        assert torch.equal(r0[k], r1[k]), f"ranks differ in {k}"
        if not one[k].dtype.is_floating_point:
            assert torch.equal(r0[k], one[k]), k
            continue
        if k.endswith(("running_mean", "running_var")):
            continue  # statistics, recomputed with the final weights: compared below
        diff = (r0[k] - one[k]).abs()
        assert float(diff.max()) <= lr_bound, k
        close += int((diff <= 1e-5 + 1e-4 * one[k].abs()).sum())
        total += diff.numel()
    # (measured: 99.85 % on an AMD Zen 3, more on an Intel Skylake-SP; the rest within the bound)
    assert close / total > 0.995, f"only {close / total:.4%} of the weights agree with one process"
    fresh = Stage1().state_dict()
    moved = sum(not torch.equal(one[k], fresh[k]) for k in one if k.endswith("weight"))
    assert moved > 50, "training changed the weights"
    l1 = [r["loss"] for r in _losses(tmp_path / "one")]
    l2 = [r["loss"] for r in _losses(tmp_path / "two")]
    assert len(l1) == len(l2) == 3
    np.testing.assert_allclose(l2, l1, rtol=1e-5)
    # BatchNorm saw the global batch on both ranks (above: the ranks' statistics are identical,
    # where local batches would give each rank its own). The final statistics, recalibrated on
    # every rank with the final weights, agree with one process's to within what the weights'
    # float noise moves them: 1 % of the tensor's norm (a channel may move by more).
    for k in one:
        if k.endswith(("running_mean", "running_var")):
            ratio = float((r0[k] - one[k]).norm() / one[k].norm())
            assert ratio <= 1e-2, f"{k}: {ratio:.2%}"


def _disparity(job, batch):
    with torch.no_grad():
        return job.depth_decoder(job.depth_encoder(batch["cur"]))[0]


def _first_layer_input(encoder, images):
    with torch.no_grad():
        return encoder.encoder.conv1((images - encoder.mean) / encoder.std)


@pytest.mark.parametrize("recalibrate", [True, False])
def test_final_batchnorm_statistics_make_eval_mode_normalise_as_training(frames, tmp_path, recalibrate):
    """Recalibrated on one clean batch, DepthNet in eval mode gives on that batch what training
    mode gives (up to the unbiased variance BatchNorm keeps); training's running averages do not.
    PoseNet runs twice per triplet: its statistics are the average over both pairs."""
    torch.manual_seed(0)
    job = Stage1()
    data = Triplets(load_sequences(frames), (64, 128), augment=True, seed=0)
    cfg = TrainConfig(stage="stage1", epochs=10, max_steps=4, batch_size=2, lr_cycle_steps=2, log_every_s=1e9,
                      batchnorm_batches=1 if recalibrate else 0)
    train(job, data, cfg, str(tmp_path), ONE, {"test": "batchnorm"}, log=lambda s: None)
    data.augment = False
    batch = torch.utils.data.default_collate([data[i] for i in global_batches(len(data), 2, 0, 0)[0]])
    evaluated = _disparity(copy.deepcopy(job).eval(), batch)
    trained = _disparity(copy.deepcopy(job).train(), batch)
    err = float(((evaluated - trained).abs() / trained.abs()).max())
    ck = torch.load(tmp_path / "stage1.ckpt", weights_only=True)
    for k, v in job.state_dict().items():
        assert torch.equal(ck["state_dict"]["model." + k], v), k
    if not recalibrate:
        assert err > 2e-3, err
        assert ck["ppgeo_train"]["batchnorm"] == "running averages of training"
        return
    assert err < 5e-4, err
    assert ck["ppgeo_train"]["batchnorm"] == "recalibrated on 1 clean batches"
    # The statistics are the clean batch's own, computed here from the first layer's input.
    x = _first_layer_input(job.depth_encoder, batch["cur"])
    bn = job.depth_encoder.encoder.bn1
    torch.testing.assert_close(bn.running_mean, x.mean((0, 2, 3)), rtol=1e-4, atol=1e-6)
    torch.testing.assert_close(bn.running_var, x.var((0, 2, 3)), rtol=1e-4, atol=1e-6)
    pairs = [_first_layer_input(job.pose_encoder, torch.cat([a, b], 1))
             for a, b in ((batch["prev"], batch["cur"]), (batch["cur"], batch["next"]))]
    bn = job.pose_encoder.encoder.bn1
    torch.testing.assert_close(bn.running_mean, sum(p.mean((0, 2, 3)) for p in pairs) / 2, rtol=1e-4, atol=1e-6)
    torch.testing.assert_close(bn.running_var, sum(p.var((0, 2, 3)) for p in pairs) / 2, rtol=1e-4, atol=1e-6)
