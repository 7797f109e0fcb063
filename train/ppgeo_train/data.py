"""Training data: frame sequences from the simulator, from camera frames and from video, as
PPGeo's triplets (stage 1 and 2) and as labelled expert steps (behaviour cloning).

A data folder is one of
  simulator episodes   `python -m ppgeo_sim collect` output: index.json, camera.json,
                       episode_<seed>/steps.jsonl and ppgeo/<step>.png (320x180)
  synthetic sequence   `python -m ppgeo_export.synthetic` output: sequence.json and frame_k.png,
                       already at the network's 320x160
  camera frames        images (jpg/png, any size, sorted by name) in the folder, or in each of
                       its sub-folders (one sequence per sub-folder); `frames_from_video` writes
                       such a folder from an MP4
Camera frames go through the export's preprocessing (resize to 320x180, rows 10..170), the one
the runtime applies, so that training sees what the car's encoder sees.

Colour augmentation follows PPGeo's recipe (colour jitter with probability 0.8, grayscale 0.2,
Gaussian blur 0.5), drawn once per triplet and applied to the networks' inputs only; the
photometric loss compares the clean frames. The draw is seeded by (seed, epoch, index), so a
sample is the same whichever rank or worker loads it and after a resume.
"""
from __future__ import annotations

import glob
import json
import math
import os
from dataclasses import dataclass, field

import numpy as np
import torch
import torchvision.transforms.v2.functional as TF
from PIL import Image

from ppgeo_export.policy import COMMANDS, NUM_WAYPOINTS, WAYPOINT_DT_S
from ppgeo_export.preprocess import resize_crop_u8

IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png")


class DataError(Exception):
    """A data folder that cannot be used, with a message saying what to do."""


@dataclass
class Sequence:
    """Consecutive frames of one drive; `steps` has the simulator's per-frame record, if any."""
    name: str
    frames: list[str]
    camera_frames: bool            # True: camera frames (preprocess); False: already 320x160
    steps: list[dict] = field(default_factory=list)
    step_s: float | None = None    # time between frames, where known


def _images_in(folder: str) -> list[str]:
    return sorted(p for p in glob.glob(os.path.join(folder, "*")) if p.lower().endswith(IMAGE_EXTENSIONS))


def load_sequences(root: str) -> list[Sequence]:
    """The sequences of a data folder (see the module docstring)."""
    if not os.path.isdir(root):
        raise DataError(f"data folder not found: {root}")
    if os.path.isfile(os.path.join(root, "index.json")):
        return _sim_episodes(root)
    if os.path.isfile(os.path.join(root, "sequence.json")):
        with open(os.path.join(root, "sequence.json")) as f:
            seq = json.load(f)
        return [Sequence("synthetic", [os.path.join(root, e["png"]) for e in seq["frames"]], False)]
    seqs = []
    if _images_in(root):
        seqs.append(Sequence(os.path.basename(root.rstrip("/")), _images_in(root), True))
    for sub in sorted(d for d in glob.glob(os.path.join(root, "*")) if os.path.isdir(d)):
        if _images_in(sub):
            seqs.append(Sequence(os.path.basename(sub), _images_in(sub), True))
    if not seqs:
        raise DataError(f"{root}: no frames (jpg/png), simulator episodes (index.json) or synthetic "
                        f"sequence (sequence.json) found; for a video, extract its frames first "
                        f"with `python -m ppgeo_train frames --video FILE --out DIR`")
    return seqs


def load_all(roots: list[str]) -> list[Sequence]:
    """The sequences of several data folders, in order."""
    return [s for root in roots for s in load_sequences(root)]


def _sim_episodes(root: str) -> list[Sequence]:
    with open(os.path.join(root, "index.json")) as f:
        index = json.load(f)
    step_s = None
    if os.path.isfile(os.path.join(root, "camera.json")):
        with open(os.path.join(root, "camera.json")) as f:
            step_s = json.load(f).get("step_s")
    seqs = []
    for ep in index["episodes"]:
        d = os.path.join(root, ep["dir"])
        with open(os.path.join(d, "steps.jsonl")) as f:
            steps = [json.loads(line) for line in f if line.strip()]
        seqs.append(Sequence(ep["dir"], [os.path.join(d, s["ppgeo"]) for s in steps], True, steps, step_s))
    if not seqs:
        raise DataError(f"{root}/index.json lists no episodes")
    return seqs


def frames_from_video(video: str, out: str, every: int = 1, limit: int | None = None, log=print) -> int:
    """Decode an MP4 (or any format OpenCV reads) to 320x180 PNG frames, every `every`-th frame."""
    import cv2
    cap = cv2.VideoCapture(video)
    if not cap.isOpened():
        raise DataError(f"cannot open video {video}")
    os.makedirs(out, exist_ok=True)
    n = kept = 0
    while limit is None or kept < limit:
        ok, bgr = cap.read()
        if not ok:
            break
        if n % every == 0:
            rgb = Image.fromarray(np.ascontiguousarray(bgr[..., ::-1]))
            rgb.resize((320, 180), Image.BILINEAR).save(os.path.join(out, f"{kept:06d}.png"))
            kept += 1
        n += 1
    log(f"{video}: {n} frames read, {kept} written to {out} (every {every})")
    return kept


def _load_image(path: str, camera_frame: bool, size: tuple[int, int]) -> np.ndarray:
    """HxWx3 u8 at the training size (height, width)."""
    with Image.open(path) as im:
        rgb = np.asarray(im.convert("RGB"))
    if camera_frame:
        rgb = resize_crop_u8(rgb)
    if rgb.shape[:2] != size:
        rgb = np.asarray(Image.fromarray(rgb).resize((size[1], size[0]), Image.BILINEAR))
    return rgb


def _to_tensor(rgb: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(rgb.transpose(2, 0, 1))).float() / 255.0


class ColourAugment:
    """PPGeo's augmentation of the networks' inputs, one draw per sample from a seeded generator."""

    def __init__(self, g: torch.Generator):
        def u(lo, hi):
            return float(lo + (hi - lo) * torch.rand((), generator=g))
        self.jitter = torch.rand((), generator=g) < 0.8
        self.brightness, self.contrast, self.saturation, self.hue = u(.8, 1.2), u(.8, 1.2), u(.8, 1.2), u(-.1, .1)
        self.grayscale = torch.rand((), generator=g) < 0.2
        self.blur = torch.rand((), generator=g) < 0.5
        self.sigma = u(0.1, 2.0)

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        if self.jitter:
            x = TF.adjust_brightness(x, self.brightness)
            x = TF.adjust_contrast(x, self.contrast)
            x = TF.adjust_saturation(x, self.saturation)
            x = TF.adjust_hue(x, self.hue)
        if self.grayscale:
            x = TF.rgb_to_grayscale(x, num_output_channels=3)
        if self.blur:
            radius = max(1, int(3 * self.sigma + 0.5))
            x = TF.gaussian_blur(x, [2 * radius + 1] * 2, [self.sigma] * 2)
        return x.clamp(0, 1)


class _Frames:
    """Decoded frames, cached per process (a 320x160 frame is 150 KB)."""

    def __init__(self, size: tuple[int, int]):
        self.size = size
        self.cache: dict[str, np.ndarray] = {}

    def __call__(self, path: str, camera_frame: bool) -> torch.Tensor:
        if path not in self.cache:
            self.cache[path] = _load_image(path, camera_frame, self.size)
        return _to_tensor(self.cache[path])


def _sample_generator(seed: int, epoch: int, index: int) -> torch.Generator:
    return torch.Generator().manual_seed((seed * 1_000_003 + epoch) * 1_000_033 + index)


class Triplets(torch.utils.data.Dataset):
    """PPGeo's (t - d, t, t + d) frame triplets within each sequence, d = `interval` frames.
    Simulator frames slower than `min_speed_mps` are left out (a standing car shows no motion)."""

    def __init__(self, sequences: list[Sequence], size=(160, 320), interval: int = 1,
                 augment: bool = True, seed: int = 0, min_speed_mps: float = 0.0):
        if interval < 1:
            raise DataError(f"the frame interval must be at least 1, not {interval}")
        self.sequences, self.interval, self.augment, self.seed = sequences, interval, augment, seed
        self.epoch = 0
        self.frames = _Frames(size)
        self.items = [(s, t) for s, seq in enumerate(sequences)
                      for t in range(interval, len(seq.frames) - interval)
                      if not seq.steps or seq.steps[t]["speed_mps"] >= min_speed_mps]
        if not self.items:
            raise DataError(f"no triplets: {sum(len(s.frames) for s in sequences)} frames in "
                            f"{len(sequences)} sequence(s) with interval {interval} and minimum "
                            f"speed {min_speed_mps} m/s")

    def __len__(self):
        return len(self.items)

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        s, t = self.items[i]
        seq, d = self.sequences[s], self.interval
        clean = {k: self.frames(seq.frames[t + o], seq.camera_frames)
                 for k, o in (("prev", -d), ("cur", 0), ("next", d))}
        aug = ColourAugment(_sample_generator(self.seed, self.epoch, i)) if self.augment else (lambda x: x)
        return {**clean, **{k + "_aug": aug(v) for k, v in clean.items()}}


def command_one_hot(command: str) -> torch.Tensor:
    name = command.replace("_", "")
    if name not in COMMANDS:
        raise DataError(f"unknown navigation command {command!r}; expected one of {COMMANDS}")
    return torch.nn.functional.one_hot(torch.tensor(COMMANDS.index(name)), len(COMMANDS)).float()


def ego_offset(a: dict, b: dict) -> tuple[float, float]:
    """Where the car is at step b in its frame at step a: (forward, left) metres. MetaDrive's 2-D
    map frame is mirrored (a growing heading turns right), so left of the car is (sin h, -cos h)."""
    dx, dy = b["x"] - a["x"], b["y"] - a["y"]
    c, s = math.cos(a["heading"]), math.sin(a["heading"])
    return c * dx + s * dy, s * dx - c * dy


def ego_waypoints(steps: list[dict], t: int, step_s: float) -> torch.Tensor | None:
    """The car's positions 0.5, 1.0, ... 3.0 s after step t in its frame at t (x forward,
    y left, metres), None where the episode ends before, or where a policy drove on the way
    (`collect --driver`): the planner learns the expert's path, not the policy's."""
    per = WAYPOINT_DT_S / step_s
    if abs(per - round(per)) > 1e-6:
        raise DataError(f"the step interval {step_s} s does not divide the waypoint interval {WAYPOINT_DT_S} s")
    per = round(per)
    if t + per * NUM_WAYPOINTS >= len(steps):
        return None
    if any(s.get("driver", "expert") != "expert" for s in steps[t:t + per * NUM_WAYPOINTS]):
        return None
    out = [ego_offset(steps[t], steps[t + k * per]) for k in range(1, NUM_WAYPOINTS + 1)]
    return torch.tensor(out, dtype=torch.float32)


class ExpertSteps(torch.utils.data.Dataset):
    """Labelled simulator steps for behaviour cloning: frame, speed, command, the expert's
    control in ppgeo-rt's convention, and the future waypoints where the episode has them."""

    def __init__(self, sequences: list[Sequence], size=(160, 320), augment: bool = True, seed: int = 0):
        self.sequences, self.augment, self.seed = sequences, augment, seed
        self.epoch = 0
        self.frames = _Frames(size)
        self.items = [(s, t) for s, seq in enumerate(sequences) for t in range(len(seq.steps))]
        if not self.items:
            raise DataError("no labelled steps: behaviour cloning needs simulator episodes "
                            "(`python -m ppgeo_sim collect`)")

    def __len__(self):
        return len(self.items)

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        s, t = self.items[i]
        seq = self.sequences[s]
        step = seq.steps[t]
        image = self.frames(seq.frames[t], seq.camera_frames)
        if self.augment:
            image = ColourAugment(_sample_generator(self.seed, self.epoch, i))(image)
        expert = step["expert"]
        wp = ego_waypoints(seq.steps, t, seq.step_s) if seq.step_s else None
        return {"image": image, "speed": torch.tensor([step["speed_mps"]], dtype=torch.float32),
                "command": command_one_hot(step["command"]),
                "control": torch.tensor([expert["steer"], expert["throttle"], expert["brake"]],
                                        dtype=torch.float32),
                "waypoints": wp if wp is not None else torch.zeros(NUM_WAYPOINTS, 2),
                "has_waypoints": torch.tensor(wp is not None)}
