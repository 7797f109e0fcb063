"""Camera frames for the golden fixtures and the int8 calibration: a synthetic road scene, an
odd-sized frame, and real frames read from a folder."""
from __future__ import annotations

import os

import numpy as np

from .errors import ExportError


def synthetic_frames(width: int = 640, height: int = 360, n: int = 3) -> list[tuple[str, np.ndarray]]:
    """A textured road scene moving towards the camera: deterministic, no data files needed."""
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
    frames = []
    for t in range(n):
        img = np.zeros((height, width, 3), np.float32)
        horizon = height * 0.45
        sky = yy < horizon
        img[sky] = np.stack([0.45 + 0.3 * yy[sky] / horizon, 0.6 + 0.2 * yy[sky] / horizon,
                             np.full(sky.sum(), 0.9)], -1)
        ground = ~sky
        depth = 1.0 / np.maximum(yy[ground] - horizon, 1.0)  # flat ground: depth ~ 1/(y - horizon)
        z = depth * 400.0 + t * 0.8                             # forward motion shifts texture
        u = (xx[ground] - width / 2) * depth * 2.0
        checker = ((np.floor(z) + np.floor(u * 4)) % 2).astype(np.float32)
        lane = (np.abs(np.abs(u) - 1.6) < 0.06).astype(np.float32)
        grey = 0.3 + 0.15 * checker + 0.5 * lane
        img[ground] = np.stack([grey, grey, grey * 0.95], -1)
        frames.append((f"synthetic_{t}", (img * 255).round().clip(0, 255).astype(np.uint8)))
    return frames


def odd_size_frame() -> tuple[str, np.ndarray]:
    """An odd-sized frame, so parity tests cover a non-trivial resize ratio."""
    yy, xx = np.mgrid[0:197, 0:333]
    img = np.stack([(xx * 255 // 332), (yy * 255 // 196), ((xx + yy) * 7) % 256], -1)
    return "odd_333x197", img.astype(np.uint8)


def load_frames(directory: str, limit: int = 4, spread: bool = False) -> list[tuple[str, np.ndarray]]:
    """Up to `limit` frames of `directory` in name order: the first ones, or with `spread` every
    n-th, n = count // limit, so that a long recording is sampled from end to end."""
    from PIL import Image
    if not os.path.isdir(directory):
        raise ExportError(f"--frames: {directory} is not a directory")
    names = sorted(f for f in os.listdir(directory) if f.lower().endswith((".jpg", ".jpeg", ".png")))
    if not names:
        raise ExportError(f"--frames: no .jpg/.jpeg/.png files in {directory}")
    if spread:
        names = names[::max(1, len(names) // limit)]
    out = []
    for f in names[:limit]:
        with Image.open(os.path.join(directory, f)) as im:
            out.append((os.path.splitext(f)[0], np.asarray(im.convert("RGB"))))
    return out


def load_calibration_frames(directory: str, count: int) -> tuple[list, list]:
    """(calibration, held out): `2 * count` frames spread over `directory` in name order, taken in
    turn, `count` each. The held-out frames judge the int8 copies against fp32."""
    if count < 2:
        raise ExportError(f"--calibration-count {count}: at least 2 frames are needed (PoseNet takes pairs)")
    frames = load_frames(directory, limit=2 * count, spread=True)
    if len(frames) < 4:
        raise ExportError(f"--calibration-frames: {directory} has fewer than 4 frames "
                          "(half calibrate, half are held out to check the accuracy)")
    return frames[::2], frames[1::2]
