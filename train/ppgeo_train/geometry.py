"""What stage 1 learnt, against ground truth: intrinsics, depth and ego-motion.

Ground truth comes from
  the synthetic sequence  K, the target's z-depth and both relative poses (sequence.json)
  synthetic drives        K and every frame's pose (drive.json); each frame's depth ray-cast again
  simulator episodes      the camera's true K (camera.json) and the car's pose per step
                          (steps.jsonl); no depth
Metrics, per triplet, averaged:
  intrinsics     fx, fy, cx, cy in pixels at 320x160 (the heads' fractions times the crop's
                 size) and their error relative to the truth
  depth          abs rel after median scaling (monocular depth has no scale)
  ego-motion     rotation error (degrees) and translation direction error (degrees) of T(0, +1);
                 the translation's scale is monocular's, so its direction is what is compared
The untrained networks' figures (no --stage1) are the reference: seeded weights whose BatchNorm
statistics are calibrated on the same frames, which is the most a network knows before training.
"""
from __future__ import annotations

import json
import math
import os

import numpy as np
import torch

from ppgeo_export import INPUT_HEIGHT, INPUT_WIDTH
from ppgeo_export.preprocess import CROP_TOP
from ppgeo_export.synthetic import load_sequence
from ppgeo_export.untrained import calibrate_batchnorm

from . import drives
from .data import Triplets, ego_offset, load_sequences
from .stage1 import Stage1, load_stage1, upsampled_depth


def _yaw(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def sim_relative_pose(a: dict, b: dict) -> np.ndarray:
    """T mapping the camera's points at step a to its points at step b (camera axes x right,
    y down, z forward), from the car's map poses (a growing heading turns right)."""
    forward, left = ego_offset(a, b)
    pose_b_in_a = np.eye(4)
    pose_b_in_a[:3, :3] = _yaw(b["heading"] - a["heading"])
    pose_b_in_a[:3, 3] = [-left, 0.0, forward]
    return np.linalg.inv(pose_b_in_a)


def _rotation_error_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    c = (np.trace(Ra.T @ Rb) - 1) / 2
    return math.degrees(math.acos(max(-1.0, min(1.0, c))))


def _direction_error_deg(ta: np.ndarray, tb: np.ndarray) -> float | None:
    na, nb = np.linalg.norm(ta), np.linalg.norm(tb)
    if na < 1e-9 or nb < 1e-9:
        return None
    return math.degrees(math.acos(max(-1.0, min(1.0, float(ta @ tb / (na * nb))))))


def ground_truth(root: str):
    """(K at 320x160, pose_of(sequence, t, interval) -> T(0,+1), depth_of(sequence, t) -> the
    frame's z-depth at 320x160 or None)."""
    if os.path.isfile(os.path.join(root, "sequence.json")):
        seq = load_sequence(root)
        return np.array(seq["K"]), (lambda s, t, d: np.array(seq["T"]["2"])), (lambda s, t: seq["depth_map"])
    index = drives.load_index(root)
    if index is not None:
        poses = index["poses"]
        return (np.array(index["K"]), (lambda s, t, d: drives.relative_pose(poses[s.name], t, d)),
                (lambda s, t: drives.depth(poses[s.name][t])))
    cam_path = os.path.join(root, "camera.json")
    if not os.path.isfile(cam_path):
        raise FileNotFoundError(f"{root}: neither sequence.json nor camera.json (the true intrinsics)")
    with open(cam_path) as f:
        cam = json.load(f)["ppgeo_320x180"]
    K = np.array([[cam["fx"], 0, cam["cx"]], [0, cam["fy"], cam["cy"] - CROP_TOP], [0, 0, 1]])
    return K, (lambda s, t, d: sim_relative_pose(s.steps[t], s.steps[t + d])), (lambda s, t: None)


@torch.no_grad()
def evaluate_model(model: Stage1, root: str, size=(160, 320), interval: int = 1, max_triplets: int = 200) -> dict:
    K_true, pose_of, depth_of = ground_truth(root)
    seqs = load_sequences(root)
    data = Triplets(seqs, size, interval, augment=False, min_speed_mps=1.0 if seqs[0].steps else 0.0)
    picks = np.linspace(0, len(data) - 1, min(max_triplets, len(data))).round().astype(int)
    h, w = size
    per_pixel = np.array([INPUT_WIDTH / w, INPUT_HEIGHT / h])
    rows = []
    for i in sorted(set(picks.tolist())):
        b = {k: v[None] for k, v in data[i].items()}
        K, T = model.intrinsics_and_motion(b["prev"], b["cur"], b["next"])
        K = K[0].double().numpy()
        fx, fy = K[0, 0] * per_pixel[0], K[1, 1] * per_pixel[1]
        cx, cy = K[0, 2] * per_pixel[0], K[1, 2] * per_pixel[1]
        s, t = data.items[i]
        T_true = pose_of(data.sequences[s], t, interval)
        depth_true = depth_of(data.sequences[s], t)
        T_pred = T[1][0].double().numpy()
        row = {"fx": fx, "fy": fy, "cx": cx, "cy": cy,
               "rotation_error_deg": _rotation_error_deg(T_pred[:3, :3], T_true[:3, :3]),
               "translation_direction_error_deg": _direction_error_deg(T_pred[:3, 3], T_true[:3, 3])}
        if depth_true is not None:
            disp = model.depth_decoder(model.depth_encoder(b["cur"]))[0]
            pred = upsampled_depth(disp, size)[0, 0].numpy()
            gt = np.asarray(torch.nn.functional.interpolate(
                torch.from_numpy(depth_true)[None, None], size, mode="bilinear", align_corners=False)[0, 0])
            pred = pred * np.median(gt) / np.median(pred)
            row["depth_abs_rel"] = float(np.mean(np.abs(pred - gt) / gt))
        rows.append(row)
    report = {"triplets": len(rows), "true": {"fx": K_true[0, 0], "fy": K_true[1, 1], "cx": K_true[0, 2], "cy": K_true[1, 2]}}
    for key in rows[0]:
        vals = [r[key] for r in rows if r[key] is not None]
        report[key] = float(np.mean(vals)) if vals else None
    for key in ("fx", "fy", "cx", "cy"):
        report[f"{key}_rel_error"] = abs(report[key] - report["true"][key]) / report["true"][key]
    return report


def untrained_stage1(root: str, size, interval: int, seed: int = 0) -> Stage1:
    """Seeded weights, BatchNorm statistics calibrated on (up to 16 of) the frames evaluated."""
    torch.manual_seed(seed)
    model = Stage1()
    data = Triplets(load_sequences(root), size, interval, augment=False)
    picks = np.linspace(0, len(data) - 1, min(16, len(data))).round().astype(int)
    batch = [data[int(i)] for i in picks]
    cur = torch.stack([b["cur"] for b in batch])
    pairs = torch.cat([torch.cat([torch.stack([b["prev"] for b in batch]), cur], 1),
                       torch.cat([cur, torch.stack([b["next"] for b in batch])], 1)])
    calibrate_batchnorm(model.depth_encoder, [cur])
    calibrate_batchnorm(model.pose_encoder, [pairs])
    return model.eval()


def evaluate(args, log=print) -> dict:
    if args.stage1:
        model, what = load_stage1(args.stage1), os.path.abspath(args.stage1)
    else:
        model, what = untrained_stage1(args.data, args.size, args.interval), "untrained"
    report = {"stage1": what, "data": os.path.abspath(args.data),
              **evaluate_model(model, args.data, args.size, args.interval, args.max_triplets)}
    text = json.dumps(report, indent=1)
    print(text)
    if args.out:
        with open(args.out, "w") as f:
            f.write(text + "\n")
    log(f"eval-geometry ({what}): fx {report['fx']:.1f} fy {report['fy']:.1f} cx {report['cx']:.1f} "
        f"cy {report['cy']:.1f} (true {report['true']['fx']:.1f} {report['true']['fy']:.1f} "
        f"{report['true']['cx']:.1f} {report['true']['cy']:.1f}), rotation error "
        f"{report['rotation_error_deg']:.3f} deg, translation direction error "
        f"{report['translation_direction_error_deg']:.2f} deg"
        + (f", depth abs rel {report['depth_abs_rel']:.3f}" if report.get("depth_abs_rel") is not None else ""))
    return report
