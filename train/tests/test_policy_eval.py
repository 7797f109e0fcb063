"""Open-loop evaluation of a trained policy: it loads what behaviour cloning wrote, predicts what
the policy itself predicts, and sets each L1 beside the best constant's."""
import json
import math
import types

import numpy as np
import torch
from PIL import Image

from ppgeo_train.bc import Policy, load_policy
from ppgeo_train.data import ExpertSteps, load_sequences
from ppgeo_train.policy_eval import evaluate, perturbed_flags, predict, report
from saving import save_checkpoints


def _episode(root, n_steps=40, perturbed_at=10):
    """A collect folder of one episode: frames that differ per step, a steer that is 0 except
    while the expert corrects a perturbation starting at `perturbed_at` (5 steps)."""
    ep = root / "episode_0"
    (ep / "ppgeo").mkdir(parents=True)
    g = np.random.default_rng(0)
    rows, x = [], 0.0
    for t in range(n_steps):
        Image.fromarray(g.integers(0, 255, (180, 320, 3), dtype=np.uint8)).save(ep / "ppgeo" / f"{t:06d}.png")
        perturbed = perturbed_at <= t < perturbed_at + 5
        rows.append({"step": t, "ppgeo": f"ppgeo/{t:06d}.png", "speed_mps": 8.0,
                     "command": "LANE_FOLLOW" if t < 20 else "LEFT",
                     "expert": {"steer": -0.3 if perturbed else 0.0, "throttle": 0.2, "brake": 0.0},
                     "perturbed": perturbed, "x": x, "y": 0.0, "heading": 0.0})
        x += 0.8
    (ep / "steps.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    (root / "index.json").write_text(json.dumps({"episodes": [{"dir": "episode_0"}]}))
    (root / "camera.json").write_text(json.dumps({"step_s": 0.1}))
    return root


def test_loaded_policy_predicts_what_the_trained_one_does(tmp_path):
    data = _episode(tmp_path / "data", n_steps=6)
    torch.manual_seed(3)
    policy = Policy().eval()
    with torch.no_grad():  # moved off the initialisation, so a loader falling back to one would show
        for p in policy.parameters():
            p.add_(torch.randn_like(p) * 0.01)
    paths = save_checkpoints(policy, tmp_path)
    loaded = load_policy(paths["cilrs.ckpt"], paths["planner.ckpt"]).eval()
    dataset = ExpertSteps(load_sequences(str(data)), augment=False)
    got = predict(loaded, dataset, batch_size=4)
    with torch.no_grad():
        batch = {k: torch.stack([dataset[i][k] for i in range(len(dataset))]) for k in dataset[0]}
        feature = policy.encoder(batch["image"])[-1].mean((2, 3))
        out, _ = policy.cilrs(feature, batch["speed"], batch["command"])
        waypoints = policy.planner(feature)
    np.testing.assert_allclose(got["control"][:, 0], (2 * out[:, 0] - 1).numpy(), atol=1e-6)
    np.testing.assert_allclose(got["control"][:, 1:], out[:, 1:].numpy(), atol=1e-6)
    np.testing.assert_allclose(got["waypoints"], waypoints.numpy(), atol=1e-5)
    np.testing.assert_array_equal(got["label"], batch["control"].numpy())


def test_correcting_steps_are_the_perturbation_and_the_five_after():
    steps = [{"perturbed": 10 <= t < 15} for t in range(30)]
    dataset = types.SimpleNamespace(sequences=[types.SimpleNamespace(steps=steps)],
                                    items=[(0, t) for t in range(30)])
    assert np.flatnonzero(perturbed_flags(dataset)).tolist() == list(range(10, 20))


def test_report_sets_the_policy_beside_the_best_constant():
    # labels: steer 0 on 6 steps, -0.3 on 4 (the corrections); the best constant is the median, 0
    label = np.zeros((10, 3), np.float32)
    label[6:, 0] = -0.3
    label[:, 1] = 0.2
    perfect = {"control": label.copy(), "label": label, "command": np.array([3] * 8 + [0] * 2),
               "has_waypoints": np.zeros(10, bool), "waypoint_label": np.zeros((10, 6, 2), np.float32)}
    corrections = np.arange(10) >= 6
    r = report(perfect, corrections)
    assert r["all"]["steer"]["steps"] == 10 and r["all"]["steer"]["l1"] == 0.0
    assert math.isclose(r["all"]["steer"]["constant_l1"], 0.3 * 4 / 10, rel_tol=1e-6)
    # within a group the constant is the group's own median: here every correction is -0.3
    assert r["correcting"]["steer"]["constant_l1"] == 0.0
    assert r["undisturbed"]["steer"]["constant_l1"] == 0.0
    assert r["steer_by_command"]["LEFT"]["steps"] == 2 and r["steer_by_command"]["RIGHT"] == {"steps": 0}
    # a policy that never steers scores what the constant does
    straight = dict(perfect, control=np.column_stack([np.zeros(10), label[:, 1:]]).astype(np.float32))
    r = report(straight, corrections)
    assert math.isclose(r["all"]["steer"]["l1"], r["all"]["steer"]["constant_l1"], rel_tol=1e-6)


def test_eval_policy_command_reports_and_writes_json(tmp_path, capsys):
    data = _episode(tmp_path / "data", n_steps=12, perturbed_at=4)
    paths = save_checkpoints(Policy(), tmp_path)
    args = types.SimpleNamespace(data=[str(data)], cilrs=paths["cilrs.ckpt"], planner=None, threads=1,
                                 out=str(tmp_path / "r.json"))
    r = evaluate(args, log=lambda s: None)
    assert "| correcting (8) | steer |" in capsys.readouterr().out
    assert json.loads((tmp_path / "r.json").read_text())["all"]["steer"]["steps"] == 12
    assert "waypoints_m" not in r
