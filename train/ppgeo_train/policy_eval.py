"""What behaviour cloning learnt, open loop: a trained policy's control and waypoints against the
expert's labels on held-out simulator episodes, beside the best constant.

A policy that leaves the road in the closed loop can still have a low training loss: the expert
steers straight most of the time, so predicting no steer already scores well. The report sets
each L1 beside the L1 of the best constant prediction on the same steps (the labels' median), and
splits the steps into those the expert drove undisturbed and those right after a steering
perturbation, where its label is the correction back to the lane: the part a policy needs to stay
on the road. A policy that has learnt to steer beats the constant clearly on both.
"""
from __future__ import annotations

import json

import numpy as np
import torch

from ppgeo_export.policy import COMMANDS

from .bc import Policy, load_policy
from .data import ExpertSteps, load_all

CONTROLS = ("steer", "throttle", "brake")


@torch.no_grad()
def predict(policy: Policy, dataset: ExpertSteps, batch_size: int = 16) -> dict[str, np.ndarray]:
    """The policy's outputs and the labels on every step of the dataset, in order."""
    rows: dict[str, list] = {k: [] for k in ("control", "label", "waypoints", "waypoint_label",
                                             "has_waypoints", "command")}
    for start in range(0, len(dataset), batch_size):
        batch = [dataset[i] for i in range(start, min(start + batch_size, len(dataset)))]
        b = {k: torch.stack([s[k] for s in batch]) for k in batch[0]}
        feature, control, _ = policy.control(b)
        rows["control"].append(control)
        rows["label"].append(b["control"])
        rows["command"].append(b["command"].argmax(1))
        rows["has_waypoints"].append(b["has_waypoints"])
        rows["waypoint_label"].append(b["waypoints"])
        if policy.planner is not None:
            rows["waypoints"].append(policy.planner(feature))
    return {k: torch.cat(v).numpy() for k, v in rows.items() if v}


def _l1_vs_constant(pred: np.ndarray, label: np.ndarray) -> dict:
    if len(label) == 0:
        return {"steps": 0}
    return {"steps": int(len(label)), "l1": float(np.abs(pred - label).mean()),
            "constant_l1": float(np.abs(label - np.median(label)).mean())}


def report(p: dict[str, np.ndarray], perturbed: np.ndarray) -> dict:
    """L1 per control against the best constant: all steps, undisturbed ones, the expert's
    corrections after a perturbation, and per navigation command."""
    out: dict = {}
    groups = {"all": np.ones(len(perturbed), bool), "undisturbed": ~perturbed, "correcting": perturbed}
    for name, sel in groups.items():
        out[name] = {c: _l1_vs_constant(p["control"][sel, i], p["label"][sel, i]) for i, c in enumerate(CONTROLS)}
    out["steer_by_command"] = {cmd: _l1_vs_constant(p["control"][p["command"] == k, 0], p["label"][p["command"] == k, 0])
                               for k, cmd in enumerate(COMMANDS)}
    if "waypoints" in p:
        has = p["has_waypoints"].astype(bool)
        err = np.abs(p["waypoints"][has] - p["waypoint_label"][has]).mean((1, 2))
        const = np.median(p["waypoint_label"][has], axis=0)
        out["waypoints_m"] = {"steps": int(has.sum()), "l1": float(err.mean()) if has.any() else None,
                              "constant_l1": float(np.abs(p["waypoint_label"][has] - const).mean()) if has.any() else None}
    return out


def perturbed_flags(dataset: ExpertSteps) -> np.ndarray:
    """Steps of a steering perturbation and the five after it, while the expert brings the car
    back (collect's perturbations last five steps)."""
    flags = []
    for s, t in dataset.items:
        steps = dataset.sequences[s].steps
        flags.append(any(steps[u].get("perturbed", False) for u in range(max(0, t - 5), t + 1)))
    return np.array(flags, bool)


def _ratio(m: dict) -> str:
    # a label that never changes (the expert's brake) has no constant to beat
    return f"{m['l1'] / m['constant_l1']:.2f}" if m["constant_l1"] > 1e-6 else "-"


def format_table(r: dict) -> str:
    lines = ["| steps | control | policy L1 | best constant L1 | ratio |", "|---|---|---:|---:|---:|"]
    for group in ("all", "undisturbed", "correcting"):
        for c in CONTROLS:
            m = r[group][c]
            if m["steps"]:
                lines.append(f"| {group} ({m['steps']}) | {c} | {m['l1']:.4f} | {m['constant_l1']:.4f} | {_ratio(m)} |")
    for cmd, m in r["steer_by_command"].items():
        if m["steps"]:
            lines.append(f"| {cmd} ({m['steps']}) | steer | {m['l1']:.4f} | {m['constant_l1']:.4f} | {_ratio(m)} |")
    if "waypoints_m" in r and r["waypoints_m"]["steps"]:
        m = r["waypoints_m"]
        lines.append(f"| with 3 s ahead ({m['steps']}) | waypoints m | {m['l1']:.3f} | {m['constant_l1']:.3f} | "
                     f"{_ratio(m)} |")
    return "\n".join(lines)


def evaluate(args, log=print) -> dict:
    seqs = load_all(args.data)
    dataset = ExpertSteps(seqs, augment=False)  # raises DataError where no step is labelled
    policy = load_policy(args.cilrs, args.planner).eval()
    if not args.planner:
        policy.planner = None  # a fresh planner's waypoints say nothing
    if args.threads:
        torch.set_num_threads(args.threads)
    log(f"eval-policy: {len(dataset)} steps of {len(seqs)} episode(s)")
    r = report(predict(policy, dataset), perturbed_flags(dataset))
    r["cilrs"], r["planner"], r["data"] = args.cilrs, args.planner, list(args.data)
    print(format_table(r))
    if args.out:
        with open(args.out, "w") as f:
            json.dump(r, f, indent=1)
    return r
