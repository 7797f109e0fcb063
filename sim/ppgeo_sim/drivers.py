"""Who drives: the ppgeo-rt daemon (over iceoryx2 and zenoh, lockstep or real time), the same
networks without the daemon (torch fp32 in a worker, or onnxruntime fp32 in this process, with
the export's preprocessing), or MetaDrive's IDM expert.

Every driver returns controls in ppgeo-rt's convention (steer + right, throttle, brake);
controls.py turns them into MetaDrive's action.
"""
import json
import os
import re
import socket
import subprocess
import time

import numpy as np

from . import CLEAN_ENV, controls, daemon_config, report
from .transport import Bus, Camera

COMMANDS = ["LEFT", "RIGHT", "STRAIGHT", "LANE_FOLLOW"]   # CILRS's one-hot order


class DriverError(RuntimeError):
    pass


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class DaemonDriver:
    """Starts `ppgeo run` on its own camera service, zenoh prefix and port, and drives with the
    controls it publishes.

    lockstep: each frame is published after the vehicle state it goes with, and the sim waits for
    the first control that names the frame's sequence before it steps. The daemon's tick rate
    then only sets how long a step waits; the episode does not depend on the machine's speed.
    realtime: a step starts every `period_s` of wall time whatever the daemon does; the newest
    control received by then is applied (the failsafe brake before the first)."""

    name = "daemon"

    def __init__(self, ppgeo: str, models: str, workdir: str, width: int, height: int, mode: str = "lockstep",
                 rate_hz: float = 10.0, conv: str = "auto", threads: int = 1, lane_every: int = 0,
                 period_s: float = 0.1, step_timeout_s: float = 60.0):
        """period_s: realtime only, the wall time of one sim step (the simulated time it spans)."""
        if mode not in ("lockstep", "realtime"):
            raise DriverError(f"mode {mode!r}: expected lockstep or realtime")
        if not os.path.isfile(ppgeo):
            raise DriverError(f"no ppgeo binary at {ppgeo}: build it (cargo build --release -p ppgeo-cli) "
                              "or give --ppgeo")
        if not os.path.isfile(os.path.join(models, "manifest.json")):
            raise DriverError(f"no models at {models} (manifest.json missing): export them with python -m ppgeo_export")
        self.mode, self.period_s, self.step_timeout_s, self.rate_hz = mode, period_s, step_timeout_s, rate_hz
        tag = f"ppgeo_sim_{os.getpid()}"
        port = _free_port()
        os.makedirs(workdir, exist_ok=True)
        # In lockstep, simulated time stands still while the sim renders and steps, and while it
        # waits for an on-time tick: the frame and the state it published must not age out
        # before the step's timeout (the daemon's limit, a minute, bounds it). In real time the
        # daemon's own limits hold.
        if mode == "lockstep" and not 0 < step_timeout_s <= 60:
            raise DriverError(f"step timeout {step_timeout_s} s: lockstep takes 0 < timeout <= 60")
        age_ms = str(round(step_timeout_s * 1000))
        ages = {"max_frame_age_ms": age_ms, "max_state_age_ms": age_ms} if mode == "lockstep" else {}
        cfg = daemon_config.write(os.path.join(workdir, "daemon.toml"), {
            "dir": json.dumps(os.path.abspath(models)), "threads": str(threads), "conv": json.dumps(conv),
            "service": json.dumps(f"{tag}/camera"), "prefix": json.dumps(tag),
            "listen": json.dumps([f"tcp/127.0.0.1:{port}"]), "rate_hz": repr(float(rate_hz)),
            "lane_every": str(lane_every), **ages})
        self.log_path = os.path.join(workdir, "daemon.log")
        self._proc = subprocess.Popen([ppgeo, "--config", cfg, "run"], stdin=subprocess.DEVNULL,
                                      stdout=subprocess.DEVNULL, stderr=open(self.log_path, "w"), env=CLEAN_ENV)
        self.camera = self.bus = None
        try:
            self.camera = Camera(f"{tag}/camera", width, height)
            self.bus = Bus(tag, f"tcp/127.0.0.1:{port}")
            self._wait_ready()
        except BaseException:
            self.close()
            raise
        # "auto" as the daemon resolved it, from its start-up line ("convolutions Int8").
        found = re.search(r"thread\(s\), convolutions (\w+)\)", open(self.log_path).read())
        self.label = f"daemon-{mode}-{found.group(1).lower() if found else conv}"
        self.seq = 0
        self.captures = {}          # frame seq -> capture ns, this episode
        self._deadline = None
        self.late_steps = 0

    def _wait_ready(self, timeout_s: float = 120.0):
        """Until the first health message: the daemon has loaded and warmed up its networks."""
        deadline = time.monotonic() + timeout_s
        while self.bus.last_health() is None:
            self._check_alive()
            if time.monotonic() > deadline:
                raise DriverError(f"ppgeo run published no health within {timeout_s:.0f} s: see {self.log_path}")
            time.sleep(0.05)

    def _check_alive(self):
        if self._proc.poll() is not None:
            tail = open(self.log_path).read()[-2000:]
            raise DriverError(f"ppgeo run exited with {self._proc.returncode}; its log ({self.log_path}) ends:\n{tail}")

    def start_episode(self, world):
        """After the world's reset: what the daemon counted while the map loaded is not the
        episode's."""
        self.captures = {}
        self._deadline = None
        self.late_steps = 0
        self._health_from = len(self.bus.health)
        self.bus.forget_before(self.seq)

    def control(self, obs, expert=None) -> dict:
        self._check_alive()
        seq = self.seq
        self.seq += 1
        state_ns = self.bus.publish_state(obs.speed_mps, obs.command)
        # The state should reach the daemon before the first tick that takes the frame. Nothing
        # acknowledges it, so lockstep checks each tick's health for when its state arrived and
        # takes the first control computed with this one; the margin only saves a tick's wait
        # (3 ms was often too short on a loaded 2-core machine).
        time.sleep(0.02)
        self.captures[seq] = self.camera.publish(obs.frame_bgr, seq)
        if self.mode == "lockstep":
            # Lockstep's results do not depend on the machine's speed, so a loaded machine only
            # makes a step wait longer; the timeout catches a daemon that stopped answering.
            timeout = self.step_timeout_s
            health_from = len(self.bus.health)
            got = self.bus.control_for(seq, timeout, state_after_ns=state_ns)
            if got is None:
                self._check_alive()
                overran = sum(h.get("reason") == "deadline_overrun" for h in self.bus.health[health_from:])
                hint = (f" {overran} ticks overran their {1000 / self.rate_hz:.0f} ms period meanwhile: the machine is too"
                        " busy for this rate (stop other work, or lower --rate-hz / raise --threads)." if overran else "")
                raise DriverError(f"no on-time control named frame {seq} within {timeout:.0f} s.{hint} See {self.log_path}")
            return dict(got[0])
        now = time.monotonic()
        if self._deadline is None:
            self._deadline = now
        self._deadline += self.period_s
        if self._deadline < now:        # the sim itself is slower than real time
            self.late_steps += 1
            self._deadline = now
        time.sleep(max(0.0, self._deadline - time.monotonic()))
        latest = self.bus.latest_control
        if latest is None:
            return {"steer": 0.0, "throttle": 0.0, "brake": 1.0, "failsafe": True, "reason": "no_control_yet",
                    "frame_seq": None}
        return dict(latest[0])

    def latencies_ms(self) -> list:
        """Frame publish -> first control naming it, for this episode's frames that got one."""
        out = []
        for seq, cap in self.captures.items():
            got = self.bus.received_for(seq)
            if got is not None:
                out.append((got[1] - cap) / 1e6)
        return out

    def episode_timing(self) -> dict:
        """What depends on the machine's speed: latencies, and the daemon's health over the
        episode (its counters' increase, and the ticks in each health state and reason)."""
        health = self.bus.health[self._health_from:]
        states = {}
        for h in health:
            key = h["state"] if h["state"] == "OK" else f"{h['state']} {h['reason']}"
            states[key] = states.get(key, 0) + 1
        counters = {}
        if health:
            first = self.bus.health[self._health_from - 1]["counters"] if self._health_from else {}
            counters = {k: v - first.get(k, 0) for k, v in health[-1]["counters"].items()}
        return {"latency_ms": report.percentiles(self.latencies_ms()),
                "frames_without_control": sum(1 for s in self.captures if self.bus.received_for(s) is None),
                "late_steps": self.late_steps, "health_ticks": states, "health_counters": counters}

    def close(self):
        try:
            if self.camera is not None:
                self.camera.close()
            if self.bus is not None:
                self.bus.close()
        finally:
            if self._proc.poll() is None:
                self._proc.terminate()
                try:
                    self._proc.wait(10)
                except subprocess.TimeoutExpired:
                    self._proc.kill()


def preprocess(frame_bgr: np.ndarray) -> np.ndarray:
    """The export's preprocessing (export/ppgeo_export/preprocess.py), which the daemon matches:
    PIL BILINEAR resize to 320x180, rows 10..170, RGB, /255, NCHW."""
    from PIL import Image
    rgb = np.ascontiguousarray(frame_bgr[..., ::-1])
    img = Image.fromarray(rgb)
    if img.size != (320, 180):
        img = img.resize((320, 180), Image.BILINEAR)
    x = np.asarray(img)[10:170].astype(np.float32) / 255.0
    return np.ascontiguousarray(x.transpose(2, 0, 1)[None])


class OrtDriver:
    """The exported fp32 encoder and CILRS head on onnxruntime, in this process, no daemon."""

    name = "ort"

    def __init__(self, models: str):
        import onnxruntime as ort
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = 1
        load = lambda f: ort.InferenceSession(os.path.join(models, f), opts, providers=["CPUExecutionProvider"])
        self.encoder, self.cilrs = load("encoder.onnx"), load("cilrs.onnx")
        self.untrained = json.load(open(os.path.join(models, "manifest.json"))).get("untrained", False)

    def start_episode(self, world):
        pass

    def control(self, obs, expert=None) -> dict:
        feature = self.encoder.run(["feature"], {"image": preprocess(obs.frame_bgr)})[0]
        onehot = np.zeros((1, 4), np.float32)
        onehot[0, COMMANDS.index(obs.command)] = 1.0
        c, pred = self.cilrs.run(None, {"feature": feature, "speed": np.array([[obs.speed_mps]], np.float32),
                                       "command": onehot})
        c = c[0]
        return {"steer": float(2.0 * c[0] - 1.0), "throttle": float(c[1]), "brake": float(c[2]),
                "pred_speed": float(pred[0, 0]), "command": obs.command, "failsafe": False}

    def close(self):
        pass


class TorchDriver:
    """The export's torch networks (encoder + CILRS, fp32), rebuilt from the same checkpoints or
    seed as `models`, in a worker process in the export's Python environment (torch does not
    share the simulator's numpy)."""

    name = "torch"

    def __init__(self, models: str, python: str, checkpoints=()):
        if not os.path.isfile(python):
            raise DriverError(f"no Python with torch at {python}: run bash scripts/test.sh once, or give --torch-python")
        cmd = [python, "-m", "ppgeo_sim.torch_worker", "--models", os.path.abspath(models)]
        for c in checkpoints:
            cmd += ["--checkpoint", c]
        env = dict(CLEAN_ENV, PYTHONPATH=os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                   OMP_NUM_THREADS="1")
        self._proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=env)
        if json.loads(self._proc.stdout.readline() or b"{}").get("ready") is not True:
            raise DriverError(f"the torch worker did not start (exit {self._proc.wait()}); see its messages above")

    def start_episode(self, world):
        pass

    def control(self, obs, expert=None) -> dict:
        h, w, _ = obs.frame_bgr.shape
        req = {"width": w, "height": h, "speed_mps": obs.speed_mps, "command": obs.command}
        self._proc.stdin.write(json.dumps(req).encode() + b"\n" + np.ascontiguousarray(obs.frame_bgr).tobytes())
        self._proc.stdin.flush()
        line = self._proc.stdout.readline()
        if not line:
            raise DriverError(f"the torch worker exited with {self._proc.wait()}")
        return dict(json.loads(line), command=obs.command, failsafe=False)

    def close(self):
        self._proc.stdin.close()
        self._proc.wait(10)


class Expert:
    """MetaDrive's IDM policy on the ego car: lane keeping by PID on the route's lanes, speed by
    IDM. `act()` is its action at the current state, in ppgeo-rt's convention."""

    def __init__(self, world, seed: int):
        from metadrive.policy.idm_policy import IDMPolicy
        self._policy = IDMPolicy(world.vehicle, seed)

    def act(self) -> dict:
        return controls.from_metadrive(self._policy.act())


class ExpertDriver:
    """Applies the expert's action: the ceiling the policies are measured against."""

    name = "expert"

    def start_episode(self, world):
        pass

    def control(self, obs, expert) -> dict:
        return dict(expert, failsafe=False)

    def close(self):
        pass


def make(name: str, args, workdir: str, width: int, height: int):
    if name == "daemon":
        return DaemonDriver(args.ppgeo, args.models, workdir, width, height, mode=args.mode, rate_hz=args.rate_hz,
                            conv=args.conv, threads=args.threads, lane_every=args.lane_every,
                            period_s=args.step_s)
    if name == "torch":
        return TorchDriver(args.models, args.torch_python, args.checkpoint)
    if name == "ort":
        return OrtDriver(args.models)
    if name == "expert":
        return ExpertDriver()
    raise DriverError(f"unknown driver {name!r}: daemon, torch, ort or expert")
