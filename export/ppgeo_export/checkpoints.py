"""Loading every checkpoint layout a PPGeo user has, with strict key checks.

A checkpoint is given as `KIND:PATH` (or just `PATH`, then the kind is detected from its keys).
Each kind yields named *parts* as state dicts in our modules' own layout:

  kind              file layout                                          parts
  lightning-stage1  {'state_dict': {'model.depth_encoder.encoder.*',     depthnet, posenet
                     'model.depth_decoder.decoder.*', 'model.pose_encoder.encoder.*',
                     'model.pose_decoder.net.*', 'model.fl.*', 'model.offset.*'}}
  lightning-stage2  {'state_dict': {'motionnet.visual_encoder.encoder.*', motionnet
                     'motionnet.motion_decoder.net.*'}} (stage-1 `model.*` keys, when the frozen
                     DepthNet/PoseNet were saved too, are loaded as stage 1)
  visual-encoder    released encoder: {'state_dict': torchvision resnet34}  visual_encoder
  depthnet          released DepthNet: {'encoder': sd, 'decoder': sd}       depthnet
                     (monodepth2 layout: `encoder.*` ResNet-18, `decoder.{0..13}.*`)
  posenet           released PoseNet: {'encoder': sd, 'decoder': sd?,     posenet parts
                     'fl': sd?, 'offset': sd?} or the flat `encoder.*`/`fl.*`/`offset.*` dict
  cilrs             DI-drive: {'model': {'_backbone.*', '_speed_in.*',   cilrs
                     '_speed_out.*', '_branches.*'}}
  planner           PPGeo planner: {'state_dict'?: {'perception.*',       planner
                     'join.*', 'decoder.*', 'output.*'}}

Classifier keys (`fc.*`) of torchvision ResNets and monodepth2's bookkeeping entries
('height', 'width', 'use_stereo') are dropped on purpose; any other unknown key, any missing key
and any shape mismatch is an error that names the keys.
"""
from __future__ import annotations

import hashlib
import os
import re
from dataclasses import dataclass, field

import torch
from torch import nn

KINDS = ("lightning-stage1", "lightning-stage2", "visual-encoder", "depthnet", "posenet",
         "cilrs", "planner")
MONODEPTH2_META = ("height", "width", "use_stereo")


class CheckpointError(Exception):
    """A checkpoint that cannot be used, with a message saying what to do."""


@dataclass
class Checkpoint:
    kind: str
    path: str
    sha256: str
    # part name -> state dict in our module layout (prefixes as in our nn.Modules)
    parts: dict[str, dict[str, torch.Tensor]] = field(default_factory=dict)
    # what ppgeo_train recorded with its own checkpoints (their `ppgeo_train` entry), else empty
    training: dict = field(default_factory=dict)


def sha256_file(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _torch_load(path: str, trust: bool):
    if not os.path.isfile(path):
        raise CheckpointError(f"checkpoint file not found: {path}")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - torch raises several unrelated types here
        if not trust:
            raise CheckpointError(
                f"{path}: cannot be read as a weights-only checkpoint ({type(e).__name__}: "
                f"{str(e).splitlines()[0][:200]}). If you trust this file, pass "
                f"--trust-checkpoints to allow full unpickling.") from e
    try:
        return torch.load(path, map_location="cpu", weights_only=False)
    except Exception as e:  # noqa: BLE001
        raise CheckpointError(f"{path}: not a torch checkpoint ({type(e).__name__}: {e})") from e


def _tensors_only(d: dict, path: str, where: str) -> dict[str, torch.Tensor]:
    if not isinstance(d, dict):
        raise CheckpointError(f"{path}: expected a state dict at {where}, found {type(d).__name__}")
    out = {}
    for k, v in d.items():
        if k in MONODEPTH2_META:
            continue
        if not isinstance(v, torch.Tensor):
            raise CheckpointError(f"{path}: entry {where}[{k!r}] is a {type(v).__name__}, not a tensor")
        out[k] = v
    return out


def _drop_fc(sd: dict[str, torch.Tensor], resnet_prefix: str) -> dict[str, torch.Tensor]:
    fc = resnet_prefix + "fc."
    return {k: v for k, v in sd.items() if not k.startswith(fc)}


def _take(sd: dict[str, torch.Tensor], prefix: str, new_prefix: str = "") -> dict[str, torch.Tensor]:
    return {new_prefix + k[len(prefix):]: v for k, v in sd.items() if k.startswith(prefix)}


def _unclaimed(sd: dict, prefixes: tuple[str, ...]) -> list[str]:
    return [k for k in sd if not k.startswith(prefixes)]


def _state_dict_of(obj, path: str, *names: str) -> dict:
    if isinstance(obj, dict):
        for n in names:
            if n in obj and isinstance(obj[n], dict):
                return obj[n]
    return obj


def detect_kind(obj) -> str | None:
    """Guess a checkpoint's kind from its keys; None when it fits no known layout."""
    if not isinstance(obj, dict):
        return None
    if "model" in obj and isinstance(obj["model"], dict) and any(
            k.startswith("_branches.") for k in obj["model"]):
        return "cilrs"
    if "encoder" in obj and isinstance(obj["encoder"], dict):
        enc = obj["encoder"]
        w = enc.get("encoder.conv1.weight", enc.get("conv1.weight"))
        if isinstance(w, torch.Tensor) and w.shape[1] == 6:
            return "posenet"
        return "depthnet"
    sd = _state_dict_of(obj, "", "state_dict")
    if not isinstance(sd, dict):
        return None
    keys = list(sd)
    if any(k.startswith("motionnet.") for k in keys):
        return "lightning-stage2"
    if any(k.startswith("model.depth_encoder.") or k.startswith("model.pose_encoder.") for k in keys):
        return "lightning-stage1"
    if any(k.startswith("perception.") for k in keys) and any(k.startswith("join.") for k in keys):
        return "planner"
    if "conv1.weight" in sd and "layer4.0.conv1.weight" in sd:
        return "visual-encoder"
    w = sd.get("encoder.conv1.weight")
    if isinstance(w, torch.Tensor) and w.shape[1] == 6:
        return "posenet"
    return None


def _check_fully_claimed(path: str, kind: str, sd: dict, prefixes: tuple[str, ...]):
    extra = _unclaimed(sd, prefixes)
    if extra:
        raise CheckpointError(
            f"{path} ({kind}): {len(extra)} unexpected key(s): {_first(extra)}; "
            f"a {kind} checkpoint holds only keys under {', '.join(prefixes)}")


def _first(keys: list[str], n: int = 5) -> str:
    keys = sorted(keys)
    s = ", ".join(keys[:n])
    return s + (f", ... ({len(keys) - n} more)" if len(keys) > n else "")


def _parse_stage1(sd: dict, path: str, kind: str) -> dict[str, dict]:
    sd = _drop_fc(_drop_fc(sd, "model.depth_encoder.encoder."), "model.pose_encoder.encoder.")
    depth_pfx = ("model.depth_encoder.", "model.depth_decoder.")
    pose_pfx = ("model.pose_encoder.", "model.pose_decoder.", "model.fl.", "model.offset.")
    parts = {}
    depth = {k[len("model."):]: v for k, v in sd.items() if k.startswith(depth_pfx)}
    pose = {k[len("model."):]: v for k, v in sd.items() if k.startswith(pose_pfx)}
    if depth:
        parts["depthnet"] = depth
    if pose:
        parts["posenet"] = pose
    return parts


def load_checkpoint(spec: str, trust: bool = False) -> Checkpoint:
    """Load `KIND:PATH` or `PATH` into named parts. Raises CheckpointError with a clear message."""
    kind, path = None, spec
    m = re.match(r"^([a-z0-9-]+):(.+)$", spec)
    if m and m.group(1) in KINDS:
        kind, path = m.group(1), m.group(2)
    elif m and not os.path.exists(spec):
        raise CheckpointError(f"unknown checkpoint kind {m.group(1)!r} in {spec!r}; "
                              f"known kinds: {', '.join(KINDS)}")
    obj = _torch_load(path, trust)
    detected = detect_kind(obj)
    if kind is None:
        if detected is None:
            keys = list(obj)[:5] if isinstance(obj, dict) else []
            raise CheckpointError(
                f"{path}: cannot tell what kind of checkpoint this is (top-level keys: {keys}); "
                f"name it explicitly as KIND:{path} with KIND one of {', '.join(KINDS)}")
        kind = detected
    training = obj.get("ppgeo_train") if isinstance(obj, dict) else None
    ck = Checkpoint(kind=kind, path=os.path.abspath(path), sha256=sha256_file(path),
                    training=training if isinstance(training, dict) else {})

    if kind in ("lightning-stage1", "lightning-stage2"):
        sd = _tensors_only(_state_dict_of(obj, path, "state_dict"), path, "state_dict")
        if kind == "lightning-stage1":
            _check_fully_claimed(path, kind, _drop_fc(_drop_fc(sd, "model.depth_encoder.encoder."),
                                 "model.pose_encoder.encoder."), ("model.",))
            ck.parts = _parse_stage1(sd, path, kind)
            if not ck.parts:
                raise CheckpointError(f"{path}: no DepthNet or PoseNet keys under 'model.'")
        else:
            sd = _drop_fc(sd, "motionnet.visual_encoder.encoder.")
            _check_fully_claimed(path, kind, sd, ("motionnet.", "model."))
            ck.parts = _parse_stage1({k: v for k, v in sd.items() if k.startswith("model.")}, path, kind)
            ck.parts["motionnet"] = _take(sd, "motionnet.")
    elif kind == "visual-encoder":
        sd = _drop_fc(_tensors_only(_state_dict_of(obj, path, "state_dict"), path, "state_dict"), "")
        ck.parts["visual_encoder"] = {"encoder." + k: v for k, v in sd.items()}
    elif kind == "depthnet":
        if not (isinstance(obj, dict) and "encoder" in obj and "decoder" in obj):
            raise CheckpointError(f"{path}: a released DepthNet holds 'encoder' and 'decoder' state dicts")
        enc = _drop_fc(_tensors_only(obj["encoder"], path, "['encoder']"), "encoder.")
        dec = _tensors_only(obj["decoder"], path, "['decoder']")
        ck.parts["depthnet"] = {**{"depth_encoder." + k: v for k, v in enc.items()},
                                **{"depth_decoder." + k: v for k, v in dec.items()}}
    elif kind == "posenet":
        flat = {}
        if isinstance(obj, dict) and "encoder" in obj and isinstance(obj["encoder"], dict):
            flat.update({"pose_encoder." + k: v for k, v in _drop_fc(
                _tensors_only(obj["encoder"], path, "['encoder']"), "encoder.").items()})
            for sub, ours in (("decoder", "pose_decoder."), ("fl", "fl."), ("offset", "offset.")):
                if sub in obj:
                    flat.update({ours + k: v for k, v in _tensors_only(obj[sub], path, f"[{sub!r}]").items()})
            extra = [k for k in obj if k not in ("encoder", "decoder", "fl", "offset", *MONODEPTH2_META)]
            if extra:
                raise CheckpointError(f"{path} (posenet): unexpected entries {_first(extra)}")
        else:
            sd = _drop_fc(_tensors_only(_state_dict_of(obj, path, "state_dict"), path, "state_dict"), "encoder.")
            _check_fully_claimed(path, kind, sd, ("encoder.", "fl.", "offset.", "net."))
            for k, v in sd.items():
                flat[("pose_encoder." if k.startswith("encoder.") else "pose_decoder." if k.startswith("net.") else "") + k] = v
        ck.parts["posenet"] = flat
    elif kind == "cilrs":
        sd = _state_dict_of(obj, path, "model", "state_dict")
        sd = _drop_fc(_tensors_only(sd, path, "['model']"), "_backbone.")
        _check_fully_claimed(path, kind, sd, ("_backbone.", "_speed_in.", "_speed_out.", "_branches."))
        ck.parts["cilrs_backbone"] = _take(sd, "_backbone.", "encoder.")
        ck.parts["cilrs"] = {k: v for k, v in sd.items() if not k.startswith("_backbone.")}
    elif kind == "planner":
        sd = _state_dict_of(obj, path, "state_dict", "model")
        sd = _drop_fc(_tensors_only(sd, path, "state_dict"), "perception.")
        _check_fully_claimed(path, kind, sd, ("perception.", "join.", "decoder.", "output."))
        ck.parts["planner_backbone"] = _take(sd, "perception.", "encoder.")
        ck.parts["planner"] = {k: v for k, v in sd.items() if not k.startswith("perception.")}
    return ck


def load_strict(module: nn.Module, sd: dict[str, torch.Tensor], what: str) -> None:
    """load_state_dict with an error that names missing/unexpected/mis-shaped keys."""
    own = module.state_dict()
    # Checkpoints from older torch versions carry no BatchNorm step counters; they are unused in
    # eval mode, so their absence is not an error.
    sd = {**{k: v for k, v in own.items() if k.endswith("num_batches_tracked")}, **sd}
    missing = [k for k in own if k not in sd]
    unexpected = [k for k in sd if k not in own]
    shapes = [f"{k} {tuple(sd[k].shape)} != expected {tuple(own[k].shape)}"
              for k in own if k in sd and tuple(sd[k].shape) != tuple(own[k].shape)]
    problems = []
    if missing:
        problems.append(f"{len(missing)} missing key(s): {_first(missing)}")
    if unexpected:
        problems.append(f"{len(unexpected)} unexpected key(s): {_first(unexpected)}")
    if shapes:
        problems.append(f"{len(shapes)} shape mismatch(es): {'; '.join(shapes[:3])}")
    if problems:
        raise CheckpointError(f"{what}: " + "; ".join(problems))
    module.load_state_dict(sd, strict=True)
