"""Synthetic drives: camera sequences with known intrinsics, poses and depth, for stage 1.

Why: stage 1 has to recover K from the images alone, and a car's video barely constrains it.
Under pure forward translation a focal length is the same warp as a depth scale; the quadratic
terms of a rotation's image motion are what separate them (Gordon et al., "Depth from videos in
the wild", 2019), and a car turns a few degrees a second. These drives turn and pitch more, in
the synthetic sequence's textured box (export's `synthetic`: exact brightness constancy, no
occlusion, texture at every pixel), so whether stage 1 *can* learn K is measured apart from
whether a given video lets it.

Each sequence: a camera moving forward 0.5-0.9 m a frame, its heading and pitch swinging
sinusoidally (up to about 7 and 3.5 degrees a frame; `--turn` scales the rates), a little roll
and bounce, a texture of its own painted on the box's walls (`WallTexture`: the synthetic
sequence's texture is projected from a point near the camera, so it barely changes as the camera
moves and would say little about depth). Frames are camera frames of 320x180, each pixel the mean of 2x2 rays (against aliasing
of the far walls' texture), rendered with K at 320x160 shifted down by the crop (rows 10..170):
the runtime's preprocessing (and the training data's) gives exactly the 320x160 images of K.
`drive.json` holds K and every frame's camera-to-world pose; the depth of a frame is ray-cast
again from its pose when evaluated (`depth`).

    python -m ppgeo_train drives --out data/drives [--sequences 32] [--frames 24] [--seed 0] [--turn 1]
"""
from __future__ import annotations

import json
import math
import os

import numpy as np
from PIL import Image

from ppgeo_export import INPUT_HEIGHT, INPUT_WIDTH
from ppgeo_export import synthetic as box
from ppgeo_export.preprocess import CROP_TOP

CAMERA_HEIGHT = INPUT_HEIGHT + 2 * CROP_TOP  # the camera frame's 180 rows
INDEX = "drive.json"


def _rotation(yaw: float, pitch: float, roll: float) -> np.ndarray:
    """Camera-to-world rotation: yaw about y (down), then pitch about x (right), then roll about z."""
    cy, sy = math.cos(yaw), math.sin(yaw)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cr, sr = math.cos(roll), math.sin(roll)
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rx = np.array([[1, 0, 0], [0, cp, -sp], [0, sp, cp]])
    rz = np.array([[cr, -sr, 0], [sr, cr, 0], [0, 0, 1]])
    return ry @ rx @ rz


def trajectory(rng: np.random.Generator, frames: int, turn: float = 1.0) -> list[np.ndarray]:
    """Camera-to-world poses (4x4) of one drive inside the box; `turn` scales the heading's,
    pitch's and roll's rates (the same swings, slower)."""
    def swing(amplitude, rate, scale=1.0):
        a, w, phase = rng.uniform(*amplitude), rng.uniform(*rate), rng.uniform(0, 2 * math.pi)
        return lambda t: a * math.sin(scale * w * t + phase)
    yaw, pitch, roll = (swing((0.1, 0.3), (0.2, 0.4), turn), swing((0.02, 0.06), (0.5, 1.0), turn),
                        swing((0.0, 0.02), (0.3, 0.8), turn))
    bounce = swing((0.0, 0.1), (0.5, 1.5))
    speed = rng.uniform(0.5, 0.9)
    position = np.array([rng.uniform(-1.0, 1.0), rng.uniform(-0.4, 0.4), rng.uniform(0.0, 2.0)])
    poses = []
    for t in range(frames):
        pose = np.eye(4)
        pose[:3, :3] = _rotation(yaw(t), pitch(t), roll(t))
        pose[:3, 3] = position + [0.0, bounce(t), 0.0]
        poses.append(pose)
        position = position + speed * np.array([math.sin(yaw(t)), 0.0, math.cos(yaw(t))])
    return poses


def camera_intrinsics() -> np.ndarray:
    """K of the 320x180 camera frame: the synthetic K (320x160) with the crop's rows above it."""
    k = box.K.copy()
    k[1, 2] += CROP_TOP
    return k


WAVELENGTHS_M = (0.45, 0.7, 1.1, 1.8, 3.0)
WAVE_AMPLITUDES = (0.35, 0.45, 0.5, 0.45, 0.35)
NOISE_CELL_M = 0.6


class WallTexture:
    """Colour as a function of the surface point's two coordinates within its wall (metres),
    per channel tanh of seeded sinusoids and value noise (the synthetic sequence's recipe), each
    wall offset by a seeded shift so that no two look alike."""

    def __init__(self, seed: int):
        rng = np.random.default_rng(seed)
        n = len(WAVELENGTHS_M)
        angles = rng.uniform(0, np.pi, (3, n))
        self.waves = np.stack([np.cos(angles), np.sin(angles)], -1) / np.array(WAVELENGTHS_M)[:, None]
        self.phases = rng.uniform(0, 2 * np.pi, (3, n))
        self.lattice = rng.uniform(-1, 1, (3, box.NOISE_LATTICE, box.NOISE_LATTICE))
        self.shifts = rng.uniform(0, 100, (3, 2))  # per wall axis (x, y, z): its (u, v) offset

    def colour(self, points: np.ndarray) -> np.ndarray:
        """Surface points (..., 3) on the box's walls -> RGB (3, ...) in [0.05, 0.95]."""
        # The wall a point lies on: the axis where it is closest to the box's bounds.
        gap = np.minimum(np.abs(points - box.BOX_MIN), np.abs(points - box.BOX_MAX))
        axis = gap.argmin(-1)
        uv = np.empty(points.shape[:-1] + (2,))
        for a, (i, j) in enumerate(((1, 2), (0, 2), (0, 1))):
            on = axis == a
            uv[on] = points[on][:, [i, j]] + self.shifts[a]
        out = []
        for c in range(3):
            s = 0.5 * box.value_noise(self.lattice[c], uv / NOISE_CELL_M)
            for wave, phase, amp in zip(self.waves[c], self.phases[c], WAVE_AMPLITUDES):
                s = s + amp * np.sin(2 * np.pi * (uv @ wave) + phase)
            out.append(0.5 + 0.45 * np.tanh(s))
        return np.stack(out)


def render_frame(pose: np.ndarray, texture: WallTexture) -> np.ndarray:
    """One 320x180 camera frame, RGB u8: each pixel the mean of four rays at +-1/4 pixel."""
    k = camera_intrinsics()
    total = 0.0
    for dx in (-0.25, 0.25):
        for dy in (-0.25, 0.25):
            shifted = k.copy()
            shifted[0, 2], shifted[1, 2] = k[0, 2] - dx, k[1, 2] - dy  # pixel (x, y) casts x + dx, y + dy
            points, _ = box.ray_cast_from(pose, shifted, INPUT_WIDTH, CAMERA_HEIGHT)
            total = total + texture.colour(points)
    return np.round(255 * (total / 4).transpose(1, 2, 0)).astype(np.uint8)


def depth(pose: np.ndarray) -> np.ndarray:
    """z-depth (metres) of the preprocessed 320x160 frame at `pose`."""
    _, z = box.ray_cast_from(pose, box.K, INPUT_WIDTH, INPUT_HEIGHT)
    return z.astype(np.float32)


def write_drives(out: str, sequences: int = 32, frames: int = 24, seed: int = 0, turn: float = 1.0,
                 log=print) -> dict:
    """Renders the drives into `out` (resumable: a sequence whose frames exist is kept)."""
    rng = np.random.default_rng(seed)
    os.makedirs(out, exist_ok=True)
    index = {"generator": "ppgeo_train.drives", "seed": seed, "turn": turn, "K": box.K.tolist(),
             "K_camera_320x180": camera_intrinsics().tolist(), "sequences": []}
    for s in range(sequences):
        name, texture_seed = f"drive_{s:03d}", int(rng.integers(1 << 31))
        poses = trajectory(rng, frames, turn)
        folder = os.path.join(out, name)
        os.makedirs(folder, exist_ok=True)
        texture = WallTexture(texture_seed)
        for t, pose in enumerate(poses):
            path = os.path.join(folder, f"{t:06d}.png")
            if not os.path.isfile(path):
                Image.fromarray(render_frame(pose, texture)).save(path + ".tmp.png")
                os.replace(path + ".tmp.png", path)
        index["sequences"].append({"dir": name, "texture_seed": texture_seed,
                                   "camera_to_world": [p.tolist() for p in poses]})
        log(f"drives: {s + 1}/{sequences} sequences ({frames} frames each) in {out}")
    with open(os.path.join(out, INDEX), "w") as f:
        json.dump(index, f, indent=1)
    return index


def load_index(root: str) -> dict | None:
    """drive.json of a drives folder, its poses as arrays; None for another kind of folder."""
    path = os.path.join(root, INDEX)
    if not os.path.isfile(path):
        return None
    with open(path) as f:
        index = json.load(f)
    index["poses"] = {s["dir"]: [np.array(p) for p in s["camera_to_world"]] for s in index["sequences"]}
    return index


def relative_pose(poses: list[np.ndarray], t: int, d: int) -> np.ndarray:
    """T mapping frame t's camera points to frame t + d's: X_{t+d} = T X_t."""
    return np.linalg.inv(poses[t + d]) @ poses[t]
