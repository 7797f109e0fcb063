"""The simulator's side of ppgeo-rt's interfaces (docs/interfaces.md): camera frames out over
iceoryx2 shared memory, vehicle state out and the daemon's outputs in over zenoh."""
import ctypes
import json
import threading
import time

import iceoryx2 as iox2
import numpy as np

MAGIC = 0x50504746
FORMAT_BGR8 = 1
ROW_ALIGN = 256   # bytes: the frame rows are padded, as many camera drivers' are


def monotonic_ns() -> int:
    return time.clock_gettime_ns(time.CLOCK_MONOTONIC)


class CameraHeader(ctypes.Structure):
    _fields_ = [("magic", ctypes.c_uint32), ("version", ctypes.c_uint16), ("format", ctypes.c_uint16),
                ("width", ctypes.c_uint32), ("height", ctypes.c_uint32), ("stride", ctypes.c_uint32),
                ("reserved", ctypes.c_uint32), ("sequence", ctypes.c_uint64), ("timestamp_ns", ctypes.c_uint64)]

    @staticmethod
    def type_name() -> str:
        return "CameraHeader"


class Camera:
    """Publishes BGR8 frames of one size, rows padded to ROW_ALIGN bytes."""

    def __init__(self, service: str, width: int, height: int):
        self.width, self.height = width, height
        self.stride = -(-3 * width // ROW_ALIGN) * ROW_ALIGN
        iox2.set_log_level_from_env_or(iox2.LogLevel.Error)
        self._node = iox2.NodeBuilder.new().create(iox2.ServiceType.Ipc)
        # The daemon opens the service with these limits; a creator must allow at least them.
        svc = (self._node.service_builder(iox2.ServiceName.new(service))
               .publish_subscribe(iox2.Slice[ctypes.c_uint8]).user_header(CameraHeader)
               .max_publishers(2).max_subscribers(4).subscriber_max_buffer_size(4)
               .subscriber_max_borrowed_samples(3).history_size(0).open_or_create())
        self._svc = svc
        self._pub = svc.publisher_builder().initial_max_slice_len(self.stride * height).create()
        self._padded = np.zeros((height, self.stride), dtype=np.uint8)  # the padding stays 0

    def publish(self, frame_bgr, sequence: int) -> int:
        """Sends one frame; returns its capture stamp (CLOCK_MONOTONIC ns)."""
        h, w, _ = frame_bgr.shape
        if (w, h) != (self.width, self.height):
            raise ValueError(f"frame is {w}x{h}, the camera publishes {self.width}x{self.height}")
        padded = self._padded
        padded[:, :3 * w] = frame_bgr.reshape(h, 3 * w)
        sample = self._pub.loan_slice_uninit(padded.nbytes)
        ctypes.memmove(sample.payload().as_ptr(), padded.ctypes.data, padded.nbytes)
        hdr = sample.user_header().contents
        hdr.magic, hdr.version, hdr.format = MAGIC, 1, FORMAT_BGR8
        hdr.width, hdr.height, hdr.stride, hdr.reserved = w, h, self.stride, 0
        hdr.sequence = sequence
        stamp = monotonic_ns()
        hdr.timestamp_ns = stamp
        sample.assume_init().send()
        return stamp

    def close(self):
        self._pub.delete()


# The daemon's failsafe reasons that come from wall time alone: in lockstep, simulated time stands
# still while the sim renders, steps or loads a map, so these are artefacts of the pause.
TIME_FAILSAFES = frozenset({"deadline_overrun", "camera_stale", "vehicle_state_stale"})


class Bus:
    """A zenoh peer of the daemon on loopback: vehicle state out; control and health in.

    Controls are kept by the camera frame they were computed from: `control_for(seq)` is the
    first control that names frame `seq` (the daemon re-runs its newest frame every tick) and is
    not a failsafe of time: a deadline overrun, or a camera or vehicle state that went stale while
    the sim rendered or loaded a map. Those say how busy the machine was, not what the policy does
    with the frame: lockstep takes the next tick, which ran on time on fresh inputs; real time
    applies whatever came last (`latest_control`). `control_for(seq, state_after_ns=t)` also
    waits for a tick whose vehicle state arrived after t (from the ages in that tick's health):
    nothing acknowledges a vehicle state, so a tick may take a new frame with the state before it."""

    def __init__(self, prefix: str, endpoint: str):
        import zenoh
        self.prefix = prefix
        conf = zenoh.Config.from_json5(json.dumps({
            "mode": "peer", "connect": {"endpoints": [endpoint]}, "listen": {"endpoints": []},
            "scouting": {"multicast": {"enabled": False}}}))
        self._session = zenoh.open(conf)
        self._state = self._session.declare_publisher(f"{prefix}/vehicle_state",
                                                      encoding=zenoh.Encoding.APPLICATION_JSON)
        self._cv = threading.Condition()
        self._controls = {}       # frame_seq -> [(control, receive ns)], every on-time one in order
        self._health_by_tick = {}  # tick -> health message
        self.latest_control = None
        self.health = []          # every health message, in arrival order
        self._subs = [self._session.declare_subscriber(f"{prefix}/control", self._on_control),
                      self._session.declare_subscriber(f"{prefix}/health", self._on_health)]

    def _on_control(self, sample):
        msg = json.loads(sample.payload.to_bytes())
        now = monotonic_ns()
        with self._cv:
            seq = msg.get("frame_seq")
            on_time = msg.get("reason") not in TIME_FAILSAFES
            if seq is not None and on_time:
                self._controls.setdefault(seq, []).append((msg, now))
            self.latest_control = (msg, now)
            self._cv.notify_all()

    def _on_health(self, sample):
        msg = json.loads(sample.payload.to_bytes())
        with self._cv:
            self.health.append(msg)
            self._health_by_tick[msg.get("tick")] = msg
            self._cv.notify_all()

    def publish_state(self, speed_mps: float, command: str) -> int:
        """Sends the vehicle state; returns when (CLOCK_MONOTONIC ns, just before sending)."""
        now = monotonic_ns()
        self._state.put(json.dumps({"speed_mps": speed_mps, "command": command, "timestamp_ns": now}))
        return now

    def control_for(self, seq: int, timeout_s: float, state_after_ns: int | None = None):
        """(control, receive ns) of the first control naming frame `seq` (with `state_after_ns`:
        the first whose tick took a vehicle state received after it), or None on timeout."""
        deadline = time.monotonic() + timeout_s
        with self._cv:
            while True:
                for got in self._controls.get(seq, []):
                    if state_after_ns is None or self._state_received_after(got[0], state_after_ns):
                        return got
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._cv.wait(left)

    def _state_received_after(self, control: dict, t_ns: int) -> bool:
        """Whether the tick of `control` ran on a vehicle state received after t_ns. Its health
        gives both inputs' ages at the tick's start, and the control the frame's capture stamp,
        so the state arrived at capture + frame age - state age (the daemon's clock is this
        machine's CLOCK_MONOTONIC). False until that health message is in."""
        health = self._health_by_tick.get(control.get("tick"))
        if health is None or health.get("frame_age_ms") is None or health.get("vehicle_state_age_ms") is None:
            return False
        received = control["capture_ns"] + 1e6 * (health["frame_age_ms"] - health["vehicle_state_age_ms"])
        # The ages are f32 milliseconds: allow for their rounding.
        return received >= t_ns - 1e5

    def received_for(self, seq: int):
        with self._cv:
            got = self._controls.get(seq)
            return got[0] if got else None

    def forget_before(self, seq: int):
        with self._cv:
            for k in [k for k in self._controls if k < seq]:
                del self._controls[k]

    def last_health(self):
        with self._cv:
            return self.health[-1] if self.health else None

    def close(self):
        for s in self._subs:
            s.undeclare()
        self._session.close()
