"""How far an int8 copy of a network is from its fp32 file, on fixed frames, in the quantities the
accuracy bound speaks of.

A `Judge` runs the fp32 file once per frame and keeps its outputs; `worst(copy)` runs a candidate
int8 copy (a path or serialised ONNX) on the same frames and returns the worst difference per
quantity. The encoder is judged through the policy heads (fp32 CILRS and planner: the control
under each of the four commands, and the waypoints), DepthNet by its median relative depth error,
PoseNet by its motion and the policy's motion head (fed the fp32 encoder's feature map) by its
own (both reported, not bounded). The held-out check of the export and the choice of
the convolutions int8 keeps in float both judge through here.
"""
from __future__ import annotations

import os

import numpy as np

from . import preprocess
from .accuracy import BOUND
from .ort import ort_session

#: The networks the export quantises, and the quantities each is judged by.
JUDGED = {"encoder.onnx": ("control", "waypoints_m"), "depth.onnx": ("depth_median_rel",),
          "pose.onnx": ("motion",), "motion.onnx": ("motion_head",)}


def feature_maps(out_dir: str, xs: list[np.ndarray]) -> list[np.ndarray]:
    """The fp32 encoder's feature map of each image tensor: what the motion head sees."""
    encoder = ort_session(os.path.join(out_dir, "encoder.onnx"))
    return [encoder.run(["feature_map"], {"image": x})[0] for x in xs]


class Judge:
    """`file`'s fp32 outputs on `frames` (RGB u8), to compare int8 copies against."""

    def __init__(self, out_dir: str, file: str, frames: list[tuple[str, np.ndarray]]):
        if file not in JUDGED:
            raise ValueError(f"{file} is not a quantised network")
        self.file, self.quantities = file, JUDGED[file]
        xs = [preprocess.to_tensor(rgb) for _, rgb in frames]
        if file == "pose.onnx":
            # Each frame with the one before it (the first with itself), as the runtime pairs them.
            self.inputs = [{"image_pair": np.concatenate([xs[i - 1] if i else x, x], axis=1)}
                           for i, x in enumerate(xs)]
        elif file == "motion.onnx":
            self.inputs = [{"feature_map": f} for f in feature_maps(out_dir, xs)]
        else:
            self.inputs = [{"image": x} for x in xs]
        if file == "encoder.onnx":
            self.heads = {h: ort_session(os.path.join(out_dir, h)) for h in ("cilrs.onnx", "planner.onnx")}
        self.reference = self._outputs(ort_session(os.path.join(out_dir, file)))

    def _outputs(self, sess) -> list[tuple[np.ndarray, ...]]:
        out = []
        for x in self.inputs:
            if self.file == "encoder.onnx":
                # The control under every command (a route may give any of them here), at a fixed
                # speed: each command has its own branch, and they differ in how much int8 moves them.
                feature = sess.run(["feature"], x)[0]
                control = np.stack([self.heads["cilrs.onnx"].run(["control"], {
                    "feature": feature, "speed": np.array([[5.0]], np.float32), "command": command})[0]
                    for command in np.eye(4, dtype=np.float32)[:, None, :]])
                out.append((control, self.heads["planner.onnx"].run(None, {"feature": feature})[0]))
            elif self.file == "depth.onnx":
                out.append((sess.run(["depth"], x)[0],))
            else:
                out.append(tuple(sess.run(["axisangle", "translation"], x)))
        return out

    def worst(self, model) -> dict[str, float]:
        """The worst difference of the int8 copy `model` (path or bytes) from fp32, per quantity."""
        worst = dict.fromkeys(self.quantities, 0.0)
        for ref, got in zip(self.reference, self._outputs(ort_session(model))):
            if self.file == "encoder.onnx":
                worst["control"] = max(worst["control"], float(np.abs(ref[0] - got[0]).max()))
                worst["waypoints_m"] = max(worst["waypoints_m"], float(np.abs(ref[1] - got[1]).max()))
            elif self.file == "depth.onnx":
                rel = float(np.median(np.abs(got[0] - ref[0]) / ref[0]))
                worst["depth_median_rel"] = max(worst["depth_median_rel"], rel)
            else:
                q = self.quantities[0]
                worst[q] = max(worst[q], *(float(np.abs(a - b).max()) for a, b in zip(ref, got)))
        return worst

    def bounded(self) -> bool:
        """Whether the bound speaks of this network's outputs (the motions are only reported)."""
        return any(q in BOUND for q in self.quantities)


def share_of_bound(worst: dict[str, float]) -> float:
    """The largest fraction of the bound any bounded quantity of `worst` uses (1.0: at the bound)."""
    return max((v / BOUND[k] for k, v in worst.items() if k in BOUND), default=0.0)
