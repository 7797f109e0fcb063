"""Synthetic calibration sequence: a textured box ray-cast from three known camera poses.

Owns the ground truth for the photometric self-calibration check: intrinsics K, the
target frame's z-depth and the relative poses T, in monodepth2/PPGeo conventions:
  * camera axes x right, y down, z forward; pixel (x, y) is the centre of column x, row y
    (x in 0..W-1, y in 0..H-1), the grid monodepth2's BackprojectDepth uses;
  * K in pixels at 320x160 (PoseNet's heads predict fx/W, fy/H, cx/W, cy/H);
  * T[s] maps target-camera points to source-camera points, X_s = T[s] X_t (monodepth2's
    `cam_T_cam`, what Project3D applies before projecting into the source).
Frames 0, 1, 2 are PPGeo's frame ids -1, 0, +1; the target is frame 1. `pose_params` gives each T
as PoseNet would output it: T[s] = transformation_from_parameters(axisangle, translation,
invert=(frame_id < 0)), i.e. the pair [earlier, later] is described by the motion that maps
earlier-camera points to later-camera points.

Scene: the inside of a closed box (ground y=+1.5, ceiling y=-3, side walls x=+-5, far wall z=24,
back wall z=-8; world = frame-0 camera), so every ray hits a surface and nothing is occluded. The
camera drives ~1 m forward per frame with a small yaw to the right and a little sideways drift.

Texture: the scene is painted with the slide a projector at PROJECTOR would cast, i.e. colour is a
function of q = (X - px, Y - py) / (Z - pz) for the surface point (X, Y, Z). This is a deterministic
function of the surface point (so brightness constancy holds exactly), continuous across the box's
seams, and its frequency in image pixels stays roughly uniform (receding planes are not compressed
towards the horizon). Per channel: tanh of a sum of seeded sinusoids (wavelengths >= ~13 px) plus
quintic-interpolated seeded value noise, mapped to [0.05, 0.95]: strong contrast, yet smooth enough
at pixel scale that bilinear warping is accurate.

Files written by `write_sequence` (`python -m ppgeo_export.synthetic --out DIR [--seed N]`):
  sequence.json  width, height, K (3x3), target, frames, depth, T {"0","2"} (4x4 row-major),
                 pose_params, intrinsics_heads, generator, seed
  frame_k.f32    raw little-endian float32, CHW 3x160x320, RGB in [0,1]
  frame_k.png    the same, round(255 x) as u8 RGB
  depth_1.f32    raw little-endian float32, HxW, the target's z-depth in metres (not ray length)
"""
from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np

from . import INPUT_HEIGHT, INPUT_WIDTH

K = np.array([[192.0, 0.0, 161.0],
              [0.0, 186.0, 78.5],
              [0.0, 0.0, 1.0]])          # fx != fy and an off-centre principal point catch swaps
BOX_MIN = np.array([-5.0, -3.0, -8.0])   # x, y (ceiling), z (back wall)
BOX_MAX = np.array([5.0, 1.5, 24.0])     # x, y (ground), z (far wall)
PROJECTOR = np.array([0.3, -0.4, -1.5])  # the texture's projection centre, behind every camera
# Camera-to-world poses of frames 0, 1, 2: position (x, y, z) in metres and yaw about y (radians).
POSITIONS = np.array([[0.0, 0.0, 0.0], [0.06, -0.02, 1.0], [0.15, -0.01, 2.05]])
YAWS = np.array([0.0, 0.035, 0.075])
TARGET = 1
WAVES_PER_UNIT_Q = (2.5, 4.0, 6.0, 9.0, 13.0)  # cycles per unit of q (~210-650 px per unit)
WAVE_AMPLITUDES = (0.6, 0.5, 0.4, 0.3, 0.2)
NOISE_CELLS_PER_UNIT_Q = 6.0
NOISE_AMPLITUDE = 0.5
NOISE_LATTICE = 64


def yaw_rotation(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def camera_to_world(k: int) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = yaw_rotation(YAWS[k])
    m[:3, 3] = POSITIONS[k]
    return m


def relative_pose(source: int, target: int = TARGET) -> np.ndarray:
    """T with X_source = T X_target (float64)."""
    return np.linalg.inv(camera_to_world(source)) @ camera_to_world(target)


def axisangle_from_rotation(r: np.ndarray) -> np.ndarray:
    angle = np.arccos(np.clip((np.trace(r) - 1) / 2, -1.0, 1.0))
    if angle < 1e-12:
        return np.zeros(3)
    w = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    return w * angle / (2 * np.sin(angle))


def pose_params(source: int, target: int = TARGET) -> dict:
    """PoseNet-style (axisangle, translation, invert) reproducing relative_pose(source)."""
    invert = source < target
    m = relative_pose(source, target)
    if invert:
        m = np.linalg.inv(m)
    return {"axisangle": axisangle_from_rotation(m[:3, :3]).tolist(),
            "translation": m[:3, 3].tolist(), "invert": bool(invert)}


def ray_cast(k: int, width: int = INPUT_WIDTH, height: int = INPUT_HEIGHT):
    """Points where frame k's pixel rays leave the box: (world points HxWx3, z-depth HxW)."""
    return ray_cast_from(camera_to_world(k), K, width, height)


def ray_cast_from(pose: np.ndarray, intrinsics: np.ndarray, width: int, height: int):
    """`ray_cast` for any camera inside the box: camera-to-world `pose` (4x4), `intrinsics` (3x3)."""
    ys, xs = np.mgrid[0:height, 0:width].astype(np.float64)
    rays = np.stack([xs, ys, np.ones_like(xs)], -1) @ np.linalg.inv(intrinsics).T  # camera rays, z = 1
    dirs = rays @ pose[:3, :3].T
    origin = pose[:3, 3]
    with np.errstate(divide="ignore"):
        exits = np.where(dirs > 0, (BOX_MAX - origin) / dirs, (BOX_MIN - origin) / dirs)
    exits[dirs == 0] = np.inf
    t = exits.min(-1)  # ray parameter; the camera ray has z = 1, so t is the z-depth
    return origin + t[..., None] * dirs, t


class Texture:
    """The seeded projected-slide texture: colour(q) per channel, see the module docstring."""

    def __init__(self, seed: int):
        rng = np.random.default_rng(seed)
        n = len(WAVES_PER_UNIT_Q)
        angles = rng.uniform(0, np.pi, (3, n))
        self.waves = np.stack([np.cos(angles), np.sin(angles)], -1) * np.array(WAVES_PER_UNIT_Q)[:, None]
        self.phases = rng.uniform(0, 2 * np.pi, (3, n))
        self.lattice = rng.uniform(-1, 1, (3, NOISE_LATTICE, NOISE_LATTICE))

    def value_noise(self, c: int, q: np.ndarray) -> np.ndarray:
        return value_noise(self.lattice[c], q * NOISE_CELLS_PER_UNIT_Q)

    def colour(self, points: np.ndarray) -> np.ndarray:
        """World points (..., 3) -> RGB (3, ...) in [0.05, 0.95]."""
        rel = points - PROJECTOR
        q = rel[..., :2] / rel[..., 2:3]
        out = []
        for c in range(3):
            s = NOISE_AMPLITUDE * self.value_noise(c, q)
            for wave, phase, amp in zip(self.waves[c], self.phases[c], WAVE_AMPLITUDES):
                s = s + amp * np.sin(2 * np.pi * (q @ wave) + phase)
            out.append(0.5 + 0.45 * np.tanh(s))
        return np.stack(out)


def value_noise(lattice: np.ndarray, g: np.ndarray) -> np.ndarray:
    """Value noise at lattice coordinates g (..., 2), the square `lattice` repeating."""
    n = lattice.shape[0]
    i = np.floor(g).astype(np.int64)
    f = g - i
    w = f * f * f * (f * (f * 6 - 15) + 10)  # quintic fade: C2 continuous
    i0, i1 = i % n, (i + 1) % n
    top = lattice[i0[..., 1], i0[..., 0]] * (1 - w[..., 0]) + lattice[i0[..., 1], i1[..., 0]] * w[..., 0]
    bot = lattice[i1[..., 1], i0[..., 0]] * (1 - w[..., 0]) + lattice[i1[..., 1], i1[..., 0]] * w[..., 0]
    return top * (1 - w[..., 1]) + bot * w[..., 1]


def render(seed: int = 0):
    """Frames (3 x 3xHxW float32) and the target's z-depth (HxW float32)."""
    texture = Texture(seed)
    frames, depth = [], None
    for k in range(len(YAWS)):
        points, z = ray_cast(k)
        assert np.all(points[..., 2] - PROJECTOR[2] > 1.0), "a visible point is behind the projector"
        frames.append(texture.colour(points).astype(np.float32))
        if k == TARGET:
            depth = z.astype(np.float32)
    return frames, depth


def write_f32(path: str, a) -> None:
    np.asarray(a, "<f4").tofile(path)


def read_f32(path: str, shape) -> np.ndarray:
    return np.fromfile(path, "<f4").reshape(shape)


def write_sequence(out: str, seed: int = 0) -> dict:
    from PIL import Image
    os.makedirs(out, exist_ok=True)
    frames, depth = render(seed)
    entries = []
    for k, img in enumerate(frames):
        write_f32(os.path.join(out, f"frame_{k}.f32"), img)
        u8 = np.round(np.clip(img, 0, 1) * 255).astype(np.uint8).transpose(1, 2, 0)
        Image.fromarray(u8).save(os.path.join(out, f"frame_{k}.png"))
        entries.append({"png": f"frame_{k}.png", "raw": f"frame_{k}.f32"})
    write_f32(os.path.join(out, "depth_1.f32"), depth)
    sources = [k for k in range(len(frames)) if k != TARGET]
    seq = {
        "width": INPUT_WIDTH, "height": INPUT_HEIGHT, "K": K.tolist(), "target": TARGET,
        "frames": entries, "depth": "depth_1.f32",
        "T": {str(s): relative_pose(s).tolist() for s in sources},
        "pose_params": {str(s): pose_params(s) for s in sources},
        "intrinsics_heads": {"focal": [K[0, 0] / INPUT_WIDTH, K[1, 1] / INPUT_HEIGHT],
                             "offset": [K[0, 2] / INPUT_WIDTH, K[1, 2] / INPUT_HEIGHT]},
        "generator": "ppgeo_export.synthetic", "seed": seed,
    }
    with open(os.path.join(out, "sequence.json"), "w") as f:
        json.dump(seq, f, indent=1)
    return seq


def load_sequence(directory: str) -> dict:
    """sequence.json with the arrays read back as float32 numpy (as the Rust side reads them)."""
    with open(os.path.join(directory, "sequence.json")) as f:
        seq = json.load(f)
    h, w = seq["height"], seq["width"]
    seq["images"] = [read_f32(os.path.join(directory, e["raw"]), (3, h, w)) for e in seq["frames"]]
    seq["depth_map"] = read_f32(os.path.join(directory, seq["depth"]), (h, w))
    seq["K_f32"] = np.array(seq["K"], np.float32)
    seq["T_f32"] = {int(s): np.array(t, np.float32) for s, t in seq["T"].items()}
    return seq


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m ppgeo_export.synthetic", description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--seed", type=int, default=0, help="texture seed (default 0)")
    args = p.parse_args(argv)
    write_sequence(args.out, args.seed)
    print(f"wrote {args.out}/sequence.json", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
