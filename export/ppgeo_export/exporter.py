"""ONNX export of the six PPGeo networks, onnxruntime verification, manifest and golden fixtures.

`export_all` is the whole export step: build (or load) the networks, trace each to ONNX (opset 17,
static batch 1), run every file in onnxruntime against torch on the same inputs (fail above 1e-4),
then write `manifest.json` and `golden/`.
"""
from __future__ import annotations

import copy
import json
import os
import platform
import sys
import time
import warnings
from dataclasses import dataclass

import numpy as np
import onnx
import onnxruntime as ort
import torch
from torch import nn

from . import INPUT_HEIGHT, INPUT_WIDTH, preprocess, quantize
from .checkpoints import Checkpoint, CheckpointError, load_strict, sha256_file
from .depth import DepthNet
from .encoders import ResnetEncoder
from .policy import COMMANDS, CILRSHead, WaypointPlanner
from .pose import MotionNet, PoseDecoder, PoseNet
from .untrained import seeded, smooth_images

OPSET = 17
TOLERANCE = 1e-4
MANIFEST_SCHEMA = 1
GOLDEN_SCHEMA = 1


class ExportError(Exception):
    pass


# ---------------------------------------------------------------------------------------------
# The graphs as exported: thin wrappers giving each network its file's inputs and outputs.

class EncoderGraph(nn.Module):
    def __init__(self, encoder: ResnetEncoder):
        super().__init__()
        self.encoder = encoder

    def forward(self, image):
        feature_map = self.encoder(image)[-1]
        return feature_map.mean(dim=(2, 3)), feature_map


class MotionGraph(nn.Module):
    def __init__(self, decoder: PoseDecoder):
        super().__init__()
        self.decoder = decoder

    def forward(self, feature_map):
        return self.decoder(feature_map)


@dataclass
class Network:
    """One exported file: its torch graph, input/output names and example inputs."""
    file: str
    graph: nn.Module
    inputs: dict[str, tuple[int, ...]]
    outputs: list[str]
    weights: dict            # provenance
    feature_source: str | None = None  # which model produced the 512-d feature it consumes/makes
    reference: nn.Module | None = None  # float64 copy of `graph`, made on first use


def _provenance_untrained(seed: int) -> dict:
    return {"trained": False, "untrained_seed": seed,
            "note": "UNTRAINED: seeded random init with calibrated BatchNorm statistics"}


def _provenance(ck: Checkpoint) -> dict:
    return {"trained": True, "checkpoint": ck.path, "checkpoint_sha256": ck.sha256, "kind": ck.kind}


def build_networks(checkpoints: list[Checkpoint], seed: int, height: int, width: int,
                   log=print) -> list[Network]:
    """The six networks, each from the checkpoint that holds it or from seeded random init."""
    parts: dict[str, tuple[dict, Checkpoint]] = {}
    for ck in checkpoints:
        for name, sd in ck.parts.items():
            if name in parts:
                raise CheckpointError(f"{name} is given twice: by {parts[name][1].path} and {ck.path}")
            parts[name] = (sd, ck)

    def make(name: str, factory, seed_offset: int, calib_channels: int | None, what: str):
        if name in parts:
            sd, ck = parts[name]
            m = factory()
            load_strict(m, sd, f"{what} from {ck.path}")
            return m.eval(), _provenance(ck)
        log(f"warning: no checkpoint for {what}: using UNTRAINED seeded weights (seed {seed + seed_offset})")
        return seeded(factory, seed + seed_offset, calib_channels, height, width), \
            _provenance_untrained(seed + seed_offset)

    # The policy feature must come from the model the heads were trained with: a CILRS or
    # planner checkpoint brings its own backbone, which then becomes encoder.onnx.
    backbone_source = next((n for n in ("cilrs_backbone", "planner_backbone") if n in parts), None)
    if "cilrs_backbone" in parts and "planner_backbone" in parts:
        a, b = parts["cilrs_backbone"][0], parts["planner_backbone"][0]
        if a.keys() != b.keys() or any(not torch.equal(a[k], b[k]) for k in a):
            raise CheckpointError(
                "the CILRS and planner checkpoints have different backbones, but encoder.onnx "
                "feeds both heads; export them in two runs (two models/ folders)")
    motion = None
    if backbone_source is not None:
        encoder, enc_prov = make(backbone_source, lambda: ResnetEncoder(34), 0, 3, "visual encoder")
        enc_prov["part"] = backbone_source
    elif "motionnet" in parts:
        motion, enc_prov = make("motionnet", MotionNet, 0, 3, "stage-2 MotionNet")
        encoder = motion.visual_encoder
        enc_prov["part"] = "motionnet.visual_encoder"
        backbone_source = "motionnet"
    elif "visual_encoder" in parts:
        encoder, enc_prov = make("visual_encoder", lambda: ResnetEncoder(34), 0, 3, "visual encoder")
        backbone_source = "visual_encoder"
    else:
        encoder, enc_prov = make("visual_encoder", lambda: ResnetEncoder(34), 0, 3, "visual encoder")
        backbone_source = "untrained"

    if motion is None:
        if "motionnet" in parts:
            motion, motion_prov = make("motionnet", MotionNet, 0, 3, "stage-2 MotionNet")
        else:
            decoder, motion_prov = make("motion_decoder", PoseDecoder, 1, None, "motion decoder")
            motion = None
    if motion is not None:
        decoder = motion.motion_decoder
        motion_prov = dict(enc_prov) if backbone_source == "motionnet" else motion_prov
        motion_prov["part"] = "motionnet.motion_decoder"
    motion_feature = "motionnet" if "motionnet" in parts else "untrained"

    cilrs, cilrs_prov = make("cilrs", CILRSHead, 2, None, "CILRS head")
    planner, planner_prov = make("planner", WaypointPlanner, 3, None, "waypoint planner")
    depthnet, depth_prov = make("depthnet", DepthNet, 4, 3, "DepthNet")
    posenet, pose_prov = make("posenet", PoseNet, 5, 6, "PoseNet")

    def head_source(trained_with: str, prov: dict) -> str:
        src = trained_with if prov["trained"] else "untrained"
        if src != backbone_source:
            log(f"warning: a head trained on features of '{src}' is fed by encoder.onnx from "
                f"'{backbone_source}'; its outputs are only meaningful if those match")
        return src

    img = (1, 3, height, width)
    fmap = (1, 512, height // 32, width // 32)
    return [
        Network("encoder.onnx", EncoderGraph(encoder), {"image": img}, ["feature", "feature_map"],
                enc_prov, backbone_source),
        Network("motion.onnx", MotionGraph(decoder), {"feature_map": fmap}, ["axisangle", "translation"],
                motion_prov, head_source(motion_feature, motion_prov)),
        Network("cilrs.onnx", cilrs, {"feature": (1, 512), "speed": (1, 1), "command": (1, 4)},
                ["control", "pred_speed"], cilrs_prov, head_source("cilrs_backbone", cilrs_prov)),
        Network("planner.onnx", planner, {"feature": (1, 512)}, ["waypoints"], planner_prov,
                head_source("planner_backbone", planner_prov)),
        Network("depth.onnx", depthnet, {"image": img}, ["disp", "depth"], depth_prov),
        Network("pose.onnx", posenet, {"image_pair": (1, 6, height, width)},
                ["axisangle", "translation", "focal", "offset"], pose_prov),
    ]


# ---------------------------------------------------------------------------------------------
# Export and verification

def _flatten_outputs(out) -> list[torch.Tensor]:
    if isinstance(out, torch.Tensor):
        return [out]
    return list(out)


def _example_inputs(net: Network, g: torch.Generator) -> dict[str, torch.Tensor]:
    xs = {}
    for name, shape in net.inputs.items():
        if name in ("image", "image_pair"):
            xs[name] = smooth_images(g, 1, shape[1], shape[2], shape[3])
        elif name == "command":
            xs[name] = torch.nn.functional.one_hot(torch.tensor([3]), 4).float()
        elif name == "speed":
            xs[name] = torch.tensor([[5.0]])
        elif name == "feature_map":
            xs[name] = torch.relu(torch.randn(*shape, generator=g))
        else:
            xs[name] = torch.rand(*shape, generator=g)
    return xs


def export_onnx(net: Network, path: str, example: dict[str, torch.Tensor]) -> None:
    net.graph.eval()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(net.graph, tuple(example.values()), path, input_names=list(net.inputs),
                          output_names=net.outputs, opset_version=OPSET, dynamo=False,
                          do_constant_folding=True)
    # torch.onnx.export restores the wrapper's own train flag recursively, which would flip the
    # BatchNorms inside back to training mode.
    net.graph.eval()
    onnx.checker.check_model(onnx.load(path))


def run_torch(net: Network, inputs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The reference: the torch module evaluated in float64.

    A float32 ResNet-34 differs from itself by ~1e-4 on its feature map between two correct
    implementations (torch vs onnxruntime accumulate in different orders), so a float32 torch run is
    no reference for a 1e-4 bound; float64 is exact to far below it and measures the ONNX file's
    own float32 error.
    """
    if net.reference is None:
        net.reference = copy.deepcopy(net.graph).double().eval()
    with torch.no_grad():
        out = net.reference(*[torch.from_numpy(inputs[n]).double() for n in net.inputs])
    return {name: o.numpy() for name, o in zip(net.outputs, _flatten_outputs(out))}


def ort_session(path: str) -> ort.InferenceSession:
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    opts.log_severity_level = 3
    return ort.InferenceSession(path, opts, providers=["CPUExecutionProvider"])


def run_ort(sess: ort.InferenceSession, inputs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    names = [o.name for o in sess.get_outputs()]
    return dict(zip(names, sess.run(names, inputs)))


def max_difference(ref: np.ndarray, got: np.ndarray) -> float:
    """max |got - ref| / max(1, |ref|): absolute for unit-scale values, relative above.

    Feature maps reach ~10 and depth 100 m; float32 rounding there is ~1e-6 relative, so a purely
    absolute 1e-4 bound would test the magnitude of the values, not the correctness of the file.
    """
    ref = ref.astype(np.float64)
    d = np.abs(got.astype(np.float64) - ref) / np.maximum(1.0, np.abs(ref))
    return float(d.max()) if d.size else 0.0


def verify(net: Network, sess: ort.InferenceSession, inputs: dict[str, np.ndarray]) -> float:
    ref = run_torch(net, inputs)
    got = run_ort(sess, inputs)
    worst = 0.0
    for name in net.outputs:
        if ref[name].shape != got[name].shape:
            raise ExportError(f"{net.file}: output {name} has shape {got[name].shape} in onnxruntime "
                              f"but {ref[name].shape} in torch")
        if not np.all(np.isfinite(got[name])):
            raise ExportError(f"{net.file}: output {name} is not finite in onnxruntime")
        diff = max_difference(ref[name], got[name])
        if diff > TOLERANCE:
            raise ExportError(f"{net.file}: onnxruntime differs from the torch float64 reference on "
                              f"{name} by {diff:.3g} "
                              f"(tolerance {TOLERANCE:g})")
        worst = max(worst, diff)
    return worst


# ---------------------------------------------------------------------------------------------
# Golden fixtures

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


def load_frames(directory: str, limit: int = 4) -> list[tuple[str, np.ndarray]]:
    from PIL import Image
    if not os.path.isdir(directory):
        raise ExportError(f"--frames: {directory} is not a directory")
    names = sorted(f for f in os.listdir(directory) if f.lower().endswith((".jpg", ".jpeg", ".png")))
    if not names:
        raise ExportError(f"--frames: no .jpg/.jpeg/.png files in {directory}")
    out = []
    for f in names[:limit]:
        with Image.open(os.path.join(directory, f)) as im:
            out.append((os.path.splitext(f)[0], np.asarray(im.convert("RGB"))))
    return out


def _write_tensor(root: str, rel: str, a: np.ndarray) -> dict:
    path = os.path.join(root, rel)
    os.makedirs(os.path.dirname(path), exist_ok=True)
    a = np.ascontiguousarray(a)
    a.astype(a.dtype.newbyteorder("<")).tofile(path)
    return {"file": rel, "shape": list(a.shape), "dtype": {"float32": "f32", "uint8": "u8"}[a.dtype.name]}


def write_golden(out_dir: str, nets: list[Network], sessions: dict, frames: list[tuple[str, np.ndarray]],
                 sequences: list[list[str]], log=print) -> dict:
    root = os.path.join(out_dir, "golden")
    by_file = {n.file: n for n in nets}
    fixtures, pairs, worst = [], [], 0.0
    inputs_by_name = {}
    for i, (name, rgb) in enumerate(frames):
        x = preprocess.to_tensor(rgb)
        inputs_by_name[name] = x
        entry = {"name": name,
                 "frame": {**_write_tensor(root, f"{name}/frame.u8", rgb), "format": "RGB8",
                           "width": int(rgb.shape[1]), "height": int(rgb.shape[0])},
                 "input": _write_tensor(root, f"{name}/input.f32", x)}
        enc = run_ort(sessions["encoder.onnx"], {"image": x})
        speed = np.array([[2.5 * i + 1.0]], np.float32)
        command = np.zeros((1, 4), np.float32)
        command[0, i % 4] = 1.0
        per_net = {
            "encoder.onnx": {"image": x},
            "motion.onnx": {"feature_map": enc["feature_map"]},
            "cilrs.onnx": {"feature": enc["feature"], "speed": speed, "command": command},
            "planner.onnx": {"feature": enc["feature"]},
            "depth.onnx": {"image": x},
        }
        entry["cilrs_inputs"] = {"speed": float(speed[0, 0]), "command": COMMANDS[i % 4]}
        entry["outputs"] = {}
        for file, ins in per_net.items():
            worst = max(worst, verify(by_file[file], sessions[file], ins))
            outs = run_ort(sessions[file], ins)
            stem = file[:-5]
            entry["outputs"][stem] = {k: _write_tensor(root, f"{name}/{stem}.{k}.f32", v) for k, v in outs.items()}
        fixtures.append(entry)
    for seq in sequences:
        for prev, cur in zip(seq, seq[1:]):
            pair = np.concatenate([inputs_by_name[prev], inputs_by_name[cur]], axis=1)
            worst = max(worst, verify(by_file["pose.onnx"], sessions["pose.onnx"], {"image_pair": pair}))
            outs = run_ort(sessions["pose.onnx"], {"image_pair": pair})
            rel = f"pairs/{prev}__{cur}"
            pairs.append({"prev": prev, "cur": cur,
                          "outputs": {"pose": {k: _write_tensor(root, f"{rel}/pose.{k}.f32", v)
                                               for k, v in outs.items()}}})
    index = {"schema": GOLDEN_SCHEMA, "tolerance": {"outputs_vs_onnxruntime": TOLERANCE,
                                                    "preprocessing": 1.0 / 255.0},
             "fixtures": fixtures, "pairs": pairs, "worst_torch_vs_onnxruntime": worst}
    with open(os.path.join(root, "index.json"), "w") as f:
        json.dump(index, f, indent=1)
    log(f"golden: {len(fixtures)} frames, {len(pairs)} pairs, torch vs onnxruntime max diff {worst:.2e}")
    return index


# ---------------------------------------------------------------------------------------------

def _io_spec(values) -> list[dict]:
    return [{"name": v.name, "shape": [int(d) for d in v.shape], "dtype": "f32"} for v in values]


def tool_versions() -> dict:
    from importlib.metadata import version
    return {"python": platform.python_version(), "torch": torch.__version__, "onnx": onnx.__version__,
            "onnxruntime": ort.__version__, "numpy": np.__version__,
            "ppgeo_export": version("ppgeo-export") if _installed("ppgeo-export") else "source"}


def _installed(dist: str) -> bool:
    from importlib.metadata import PackageNotFoundError, version
    try:
        version(dist)
        return True
    except PackageNotFoundError:
        return False


def load_calibration_frames(directory: str, count: int) -> tuple[list, list]:
    """(calibration, held out): every other frame of `directory` in name order, up to `count`
    each. The held-out frames judge the int8 copies against fp32."""
    if count < 2:
        raise ExportError(f"--calibration-count {count}: at least 2 frames are needed (PoseNet takes pairs)")
    frames = load_frames(directory, limit=2 * count)
    if len(frames) < 4:
        raise ExportError(f"--calibration-frames: {directory} has fewer than 4 frames "
                          "(half calibrate, half are held out to check the accuracy)")
    return frames[::2], frames[1::2]


def calibrate_int8(out_dir: str, files: dict, frames: list[tuple[str, np.ndarray]], log=print) -> None:
    """Add each conv network's int8 calibration to its manifest entry, and its onnxruntime QDQ
    copy as a file entry of its own (precision int8)."""
    for file in list(files):
        inputs = quantize.calibration_inputs(file, frames)
        if inputs is None:
            continue
        t = time.monotonic()
        ref = file[:-len(".onnx")] + ".int8.onnx"
        scales = quantize.quantize(os.path.join(out_dir, file), os.path.join(out_dir, ref), inputs)
        files[file]["int8"] = {"reference": ref, "scheme": quantize.SCHEME,
                               "calibration_frames": [n for n, _ in frames], "activation_scales": scales}
        files[ref] = {**{k: files[file][k] for k in ("inputs", "outputs", "weights")},
                      "sha256": sha256_file(os.path.join(out_dir, ref)),
                      "bytes": os.path.getsize(os.path.join(out_dir, ref)),
                      "precision": "int8", "quantized_from": file}
        log(f"int8: {file} -> {ref}, {len(scales)} convolutions calibrated on {len(frames)} frames "
            f"({time.monotonic() - t:.1f} s)")


def export_all(out_dir: str, checkpoints: list[Checkpoint], seed: int = 0,
               frames_dir: str | None = None, height: int = INPUT_HEIGHT, width: int = INPUT_WIDTH,
               calibration_dir: str | None = None, calibration_count: int = 8, log=print) -> dict:
    if (height, width) != (INPUT_HEIGHT, INPUT_WIDTH):
        raise ExportError(f"input {width}x{height} is not supported: PPGeo networks take "
                          f"{INPUT_WIDTH}x{INPUT_HEIGHT} (the preprocessing crop is fixed)")
    torch.set_num_threads(max(1, os.cpu_count() or 1))
    os.makedirs(out_dir, exist_ok=True)
    t0 = time.monotonic()
    nets = build_networks(checkpoints, seed, height, width, log=log)
    g = torch.Generator().manual_seed(seed + 100)
    sessions, files = {}, {}
    for k, net in enumerate(nets, 1):
        t = time.monotonic()
        path = os.path.join(out_dir, net.file)
        example = _example_inputs(net, g)
        export_onnx(net, path, example)
        sess = ort_session(path)
        diff = verify(net, sess, {n: v.numpy() for n, v in example.items()})
        sessions[net.file] = sess
        files[net.file] = {
            "sha256": sha256_file(path),
            "bytes": os.path.getsize(path),
            "inputs": _io_spec(sess.get_inputs()),
            "outputs": _io_spec(sess.get_outputs()),
            "precision": "fp32",
            "weights": net.weights,
        }
        if net.feature_source is not None:
            files[net.file]["feature_source"] = net.feature_source
        log(f"[{k}/{len(nets)}] {net.file}: ok, onnxruntime vs torch (f64) max diff {diff:.2e} "
            f"({time.monotonic() - t:.1f} s)")
    frames = synthetic_frames() + [odd_size_frame()]
    sequences = [[n for n, _ in frames if n.startswith("synthetic_")]]
    if frames_dir:
        real = load_frames(frames_dir)
        frames += real
        sequences.append([n for n, _ in real])
    write_golden(out_dir, nets, sessions, frames, sequences, log=log)
    int8 = None
    if calibration_dir:
        calibration, held_out = load_calibration_frames(calibration_dir, calibration_count)
        calibrate_int8(out_dir, files, calibration, log=log)
        int8 = quantize.evaluate(out_dir, held_out)
        w = int8["worst"]
        log(f"int8 vs fp32 (onnxruntime) on {len(held_out)} held-out frames: control {w['control']:.2e}, "
            f"waypoints {w['waypoints_m']:.2e} m, depth median rel {w['depth_median_rel']:.2e}: "
            + ("within" if int8["within_bound"] else "OUTSIDE") + " the bound")
    untrained = [f for f, e in files.items() if not e["weights"]["trained"]]
    manifest = {
        "schema": MANIFEST_SCHEMA,
        "producer": "ppgeo_export",
        "untrained": bool(untrained),
        "untrained_files": untrained,
        "input": {"height": height, "width": width, "channels": 3, "range": [0.0, 1.0]},
        "preprocessing": preprocess.describe(),
        "opset": OPSET,
        "files": files,
        "golden": {"index": "golden/index.json",
                   "sha256": sha256_file(os.path.join(out_dir, "golden", "index.json"))},
        "commands": list(COMMANDS),
        **({"int8": int8} if int8 else {}),
        "tools": tool_versions(),
    }
    with open(os.path.join(out_dir, "manifest.json"), "w") as f:
        json.dump(manifest, f, indent=2)
        f.write("\n")
    log(f"wrote {out_dir}/manifest.json ({len(files)} networks, {time.monotonic() - t0:.1f} s)"
        + (f"; UNTRAINED: {', '.join(untrained)}" if untrained else ""))
    return manifest
