"""ppgeo-rt in closed loop in MetaDrive: the real daemon over iceoryx2 and zenoh, the real
simulator, headless on the CPU. Run by scripts/test.sh in the simulator's environment."""
import json
import os
import subprocess
import sys
import warnings

import numpy as np
import pytest

from ppgeo_sim import CLEAN_ENV, controls
from ppgeo_sim.drivers import DaemonDriver
from ppgeo_sim.episode import run_episode
from ppgeo_sim.world import World, WorldConfig

SIM = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# The daemon's rate in these tests: a tick must fit its period on every CPU the suite runs on
# (tract's own convolutions, where a CPU lacks ours, take about 120 ms), or lockstep waits for
# a tick that never runs on time.
RATE_HZ = 5


def need(var: str) -> str:
    v = os.environ.get(var)
    if not v:
        pytest.fail(f"{var} is not set: run bash scripts/test.sh")
    return v


@pytest.fixture(scope="module")
def world():
    w = World(WorldConfig(max_steps=20))  # MetaDrive allows one engine per process
    yield w
    w.close()


def test_control_convention_is_a_steer_sign_flip_and_one_pedal():
    assert controls.to_metadrive(0.5, 0.6, 0.0) == [-0.5, 0.6]      # ppgeo + right, MetaDrive + left
    assert controls.to_metadrive(-0.25, 0.0, 0.8) == [0.25, -0.8]   # brake is the negative pedal
    assert controls.to_metadrive(2.0, 1.0, 0.0) == [-1.0, 1.0]      # clipped to MetaDrive's range
    for steer, pedal in [(0.3, 0.5), (-0.7, -0.2), (0.0, 0.0)]:
        c = controls.from_metadrive([steer, pedal])
        assert controls.to_metadrive(c["steer"], c["throttle"], c["brake"]) == [steer, pedal]


def test_navigation_commands_agree_with_the_expert_steering(world):
    """Seed 1's route turns at three junctions. While the command says LEFT, the IDM expert
    (which follows the route's lanes, not the command) steers left in MetaDrive's convention
    (action > 0), and right while it says RIGHT: the command's sign is the road's."""
    from ppgeo_sim.drivers import Expert
    world.cfg.max_steps = 400
    try:
        obs = world.reset(1)
        expert = Expert(world, 1)
        steer = {}
        completion = [obs.route_completion]
        outcome = None
        while outcome is None:
            action = controls.to_metadrive(**{k: v for k, v in expert.act().items()})
            steer.setdefault(obs.command, []).append(action[0])
            obs, outcome = world.step(action)
            completion.append(obs.route_completion)
    finally:
        world.cfg.max_steps = 20
    assert outcome == "arrived", outcome
    assert {"LEFT", "RIGHT", "LANE_FOLLOW"} <= set(steer), set(steer)
    assert np.mean(steer["LEFT"]) > 0.02, np.mean(steer["LEFT"])
    assert np.mean(steer["RIGHT"]) < -0.02, np.mean(steer["RIGHT"])
    assert all(b >= a - 1e-9 for a, b in zip(completion, completion[1:])), "route completion went backwards"
    assert completion[-2] > 0.8


def image_shift_px(a: np.ndarray, b: np.ndarray) -> int:
    """How far (pixels, + right) the content of frame `b` moved against frame `a`: phase
    correlation of the two grey images. Independent of any coordinate convention."""
    fa, fb = np.fft.fft2(a.mean(axis=2)), np.fft.fft2(b.mean(axis=2))
    r = fb * np.conj(fa)
    corr = np.fft.ifft2(r / (np.abs(r) + 1e-9)).real
    _, dx = np.unravel_index(np.argmax(corr), corr.shape)
    return int(dx if dx <= corr.shape[1] // 2 else dx - corr.shape[1])


@pytest.mark.parametrize("release,steer", [("PPGEO_TEST_STEER_RIGHT_MODELS", 0.5), ("PPGEO_TEST_STEER_LEFT_MODELS", -0.5)])
def test_steer_sign_end_to_end(world, tmp_path, release, steer):
    """A release whose CILRS head outputs a constant steer (+0.5: right) drives through the
    daemon: the published steer, the action MetaDrive applies, the car's offset from its lane
    and the camera's own view (the scene moves left when the car turns right) all agree."""
    d = DaemonDriver(need("PPGEO_BIN"), need(release), str(tmp_path), 640, 360, rate_hz=RATE_HZ)
    try:
        ep = run_episode(world, d, 100, strip_every=4)
    finally:
        d.close()
    assert len(ep.steps) >= 10, ep.outcome
    for s in ep.steps:
        assert not s.failsafe and s.steer == pytest.approx(steer, abs=1e-5)
        assert s.action[0] == pytest.approx(-steer, abs=1e-5)     # MetaDrive: + is left
        assert s.action[1] == pytest.approx(0.6, abs=1e-5)
    assert np.sign(ep.steps[-1].lateral_m) == -np.sign(steer), ep.steps[-1].lateral_m
    assert abs(ep.steps[-1].lateral_m) > 0.2
    frames = [s[1] for s in ep.strip]
    shift = sum(image_shift_px(a, b) for a, b in zip(frames, frames[1:]))
    assert np.sign(shift) == -np.sign(steer) and abs(shift) >= 10, shift


def run_cli(out, *args):
    cmd = [sys.executable, "-m", "ppgeo_sim", "eval", "--out", str(out), "--seeds", "100", "--max-steps", "20",
           "--models", need("PPGEO_TEST_MODELS"), "--ppgeo", need("PPGEO_BIN"), "--rate-hz", str(RATE_HZ), *args]
    r = subprocess.run(cmd, env=dict(CLEAN_ENV, PYTHONPATH=SIM), capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    steps = [json.loads(l) for l in open(out / "steps.jsonl")]
    episodes = [json.loads(l) for l in open(out / "episodes.jsonl")]
    return steps, episodes


def frames_agree(a: list, b: list) -> int:
    """How many leading steps of two step logs saw the same frame."""
    n = 0
    while n < min(len(a), len(b)) and a[n]["frame_crc32"] == b[n]["frame_crc32"]:
        n += 1
    return n


def test_lockstep_episodes_are_identical_and_every_frame_gets_one_control(tmp_path):
    """The CLI on the same seed in fresh processes through the real daemon (untrained models, int8
    where the CPU has it): every frame gets a control naming it, MetaDrive applies exactly that
    control, and two runs that saw the same frames have identical step logs and metrics. The
    in-process fp32 references (torch, onnxruntime) agree with each other, and with the daemon on
    the first frame (same state) within the manifest's accuracy bound."""
    steps1, eps1 = run_cli(tmp_path / "a", "--driver", "daemon", "--driver", "torch", "--driver", "ort",
                           "--torch-python", need("PPGEO_TORCH_PYTHON"))
    label = next(s["driver"] for s in steps1 if s["driver"].startswith("daemon-lockstep-"))
    daemon1 = [s for s in steps1 if s["driver"] == label]
    assert len(daemon1) == 20 and [s["frame_seq"] for s in daemon1] == list(range(20))
    for s in daemon1:
        assert s["action"] == pytest.approx(controls.to_metadrive(s["steer"], s["throttle"], s["brake"]), abs=1e-6)
    assert eps1[0]["timing"]["frames_without_control"] == 0
    assert eps1[0]["timing"]["latency_ms"]["n"] == 20
    assert (tmp_path / "a" / "summary.md").read_text().count(f"| {label} |") == 1
    assert (tmp_path / "a" / "path_seed100.png").stat().st_size > 10_000

    # MetaDrive's renderer is not bit-exact between processes: one frame of this map comes out in
    # one of two versions, a pixel or two apart by a level or a few, at random per fresh process
    # (measured by replaying fixed actions: no driver is involved; rendered again in the same
    # process, a frame does not change). Where two runs saw the same frames, everything the
    # daemon answered must be the same bit for bit; a frame rendered otherwise ends what can be
    # compared, so a further run is tried until one pair agrees on every frame.
    runs = [(daemon1, eps1[0])]
    agreed = 0
    while agreed < 20 and len(runs) < 4:
        steps, eps = run_cli(tmp_path / f"run{len(runs)}", "--driver", "daemon")
        runs.append((steps, eps[0]))
        for i, (a, ep_a) in enumerate(runs[:-1]):
            n = frames_agree(a, steps)
            assert n >= 1, "the first frame of a map must render the same in every process"
            assert a[:n] == steps[:n], f"run {i} and run {len(runs) - 1} saw the same {n} frames and differ"
            if n == 20:
                strip = lambda e: {k: v for k, v in e.items() if k != "timing"}
                assert strip(ep_a) == strip(eps[0])
            agreed = max(agreed, n)
    if agreed < 20:
        warnings.warn(f"no two of {len(runs)} runs rendered all 20 frames alike: compared on the first {agreed}")

    first = {s["driver"]: s for s in steps1 if s["step"] == 0}
    bound = json.load(open(os.path.join(need("PPGEO_TEST_MODELS"), "manifest.json")))["accuracy_bound"]["control"]
    for k in ("steer", "throttle", "brake"):
        assert first["torch"][k] == pytest.approx(first["ort"][k], abs=1e-4), k
        assert first[label][k] == pytest.approx(first["ort"][k], abs=bound), k


def test_collect_writes_frames_labels_and_the_true_camera(world, tmp_path):
    """Two short expert episodes with steering noise: every step has its two frames and a label;
    on perturbed steps the applied steer differs from the label, elsewhere it is the label; a
    second run resumes; the intrinsics in camera.json agree with panda3d's own projection of a
    point."""
    from ppgeo_sim.collect import NOISE_FREE_STEPS, collect
    from PIL import Image
    world.cfg.max_steps = 30
    try:
        index = collect(world, [3, 4], str(tmp_path), noise_prob=0.5, noise_steps=3, noise_std=0.1, log=lambda m: None)
    finally:
        world.cfg.max_steps = 20
    assert [e["seed"] for e in index["episodes"]] == [3, 4] and index["frames"] == 60
    assert index["frames_per_cpu_minute"] > 0
    perturbed = 0
    for e in index["episodes"]:
        rows = [json.loads(line) for line in open(tmp_path / e["dir"] / "steps.jsonl")]
        assert len(rows) == e["frames"] == 30
        for r in rows:
            assert Image.open(tmp_path / e["dir"] / r["native"]).size == (640, 360)
            assert Image.open(tmp_path / e["dir"] / r["ppgeo"]).size == (320, 180)
            assert r["command"] in ("LEFT", "RIGHT", "STRAIGHT", "LANE_FOLLOW")
            assert (r["applied"]["steer"] != r["expert"]["steer"]) == r["perturbed"]
            assert not r["perturbed"] or r["step"] >= NOISE_FREE_STEPS
            perturbed += r["perturbed"]
    assert perturbed > 0
    # The same command again resumes: the finished seeds are skipped, the index keeps them.
    said = []
    again = collect(world, [3, 4], str(tmp_path), noise_prob=0.5, noise_steps=3, noise_std=0.1, log=said.append)
    assert again["episodes"] == index["episodes"] and again["frames"] == 60
    assert any("seeds [3, 4] are done" in m for m in said)
    with pytest.raises(ValueError, match="other settings"):
        collect(world, [5], str(tmp_path), noise_prob=0.1, log=lambda m: None)
    cam = json.load(open(tmp_path / "camera.json"))["native"]
    from panda3d.core import Point2, Point3
    lens = world.vehicle.image_sensors["rgb_camera"].get_lens()
    film = Point2()
    assert lens.project(Point3(1.5, 10.0, -0.8), film)   # panda3d camera space: x right, y forward, z up
    u = cam["cx"] + cam["fx"] * 1.5 / 10.0
    v = cam["cy"] + cam["fy"] * 0.8 / 10.0
    assert u == pytest.approx((film.x + 1) / 2 * cam["width"], abs=0.01)
    assert v == pytest.approx((1 - film.y) / 2 * cam["height"], abs=0.01)


def test_collect_with_a_policy_driving_labels_its_states_and_takes_over_off_the_lane(world, tmp_path):
    """DAgger: the release that always steers right (+0.5) drives through the daemon while the
    expert labels every step. The car drifts right; past the takeover offset the expert drives
    it back to the lane's centre, then hands back. Every row's label is the expert's action at
    that state, and what was applied is the driver's. (A constant +0.5 at speed swings the car
    off the road within a few steps after the hand-back: the episode is kept short.)"""
    from ppgeo_sim.collect import collect
    d = DaemonDriver(need("PPGEO_BIN"), need("PPGEO_TEST_STEER_RIGHT_MODELS"), str(tmp_path / "daemon"), 640, 360,
                     rate_hz=RATE_HZ)
    world.cfg.max_steps = 36
    try:
        index = collect(world, [100], str(tmp_path / "data"), noise_prob=0.0, driver=d, takeover_m=0.3,
                        log=lambda m: None)
    finally:
        world.cfg.max_steps = 20
        d.close()
    e = index["episodes"][0]
    assert index["driver"] == {"name": d.label, "takeover_m": 0.3}
    rows = [json.loads(line) for line in open(tmp_path / "data" / e["dir"] / "steps.jsonl")]
    assert len(rows) == e["frames"] and e["outcome"] in ("timeout", "out_of_road")
    drivers = [r["driver"] for r in rows]
    assert e["policy_driven"] == drivers.count("policy")
    takeovers = [i for i in range(1, len(rows)) if drivers[i - 1:i + 1] == ["policy", "expert"]]
    handbacks = [i for i in range(1, len(rows)) if drivers[i - 1:i + 1] == ["expert", "policy"]]
    assert drivers[0] == "policy" and takeovers and handbacks and handbacks[0] > takeovers[0], drivers
    for i in takeovers:
        assert rows[i]["lateral_m"] < -0.3 <= rows[i - 1]["lateral_m"]      # right of the centre: negative
    for i in handbacks:
        assert abs(rows[i]["lateral_m"]) <= 0.3 / 4 < abs(rows[i - 1]["lateral_m"])
    for r in rows:
        acting = 0.5 if r["driver"] == "policy" else r["expert"]["steer"]
        assert r["applied"]["steer"] == pytest.approx(acting, abs=1e-5)
    # The label is the expert's correction: back to the left where the policy has drifted right.
    assert all(r["expert"]["steer"] < 0 for r in rows if r["driver"] == "policy" and r["lateral_m"] < -0.2)
    with pytest.raises(ValueError, match="takeover offset 0"):
        collect(world, [100], str(tmp_path / "none"), driver=d, takeover_m=0, log=lambda m: None)


def test_an_episode_does_not_depend_on_the_episodes_before_it(tmp_path):
    """The expert drives map 1000, then 1003, then 1000 again in one eval: the two episodes on
    map 1000 are identical step for step in everything the physics decides (a MetaDrive reset
    alone keeps physics state from the episode before: they would part after about 20 steps).
    The expert reads no pixels; the frames themselves may differ on a revisited map (the
    renderer's caveat in docs/closed_loop.md), and how many did is shown."""
    steps, episodes = run_cli(tmp_path, "--driver", "expert", "--seeds", "1000,1003,1000", "--max-steps", "60",
                              "--plots", "0")
    runs = [[s for s in steps if s["seed"] == 1000][i * 60:(i + 1) * 60] for i in range(2)]
    assert [e["steps"] for e in episodes] == [60, 60, 60]
    assert runs[0][30]["speed_mps"] > 3.0  # the car is moving: the physics has something to repeat
    physics = [[{k: v for k, v in s.items() if k != "frame_crc32"} for s in run] for run in runs]
    assert physics[0] == physics[1]
    other_frames = sum(a["frame_crc32"] != b["frame_crc32"] for a, b in zip(*runs))
    if other_frames:
        warnings.warn(f"map 1000 driven again in the same process: {other_frames} of 60 frames rendered "
                      "otherwise (the same physics)")


FAILING_DRIVER = """
import sys
from ppgeo_sim import cli, drivers

class GoesAway(drivers.ExpertDriver):
    episodes = 0

    def start_episode(self, world):
        GoesAway.episodes += 1

    def control(self, obs, expert):
        if GoesAway.episodes == 2:
            raise drivers.DriverError("the driver went away")
        return super().control(obs, expert)

drivers.make = lambda *args, **kwargs: GoesAway()
sys.exit(cli.main(sys.argv[1:]))
"""


def test_an_eval_whose_driver_fails_keeps_the_episodes_before_it(tmp_path):
    """A driver that fails on the second map (as a daemon that stops answering does) ends the
    eval with exit status 1 and says why, and the first map's episode is still written."""
    cmd = [sys.executable, "-c", FAILING_DRIVER, "eval", "--driver", "expert", "--seeds", "1000,1003",
           "--max-steps", "10", "--plots", "0", "--out", str(tmp_path)]
    r = subprocess.run(cmd, env=dict(CLEAN_ENV, PYTHONPATH=SIM), capture_output=True, text=True, timeout=600)
    assert r.returncode == 1, r.stderr[-3000:]
    assert "error: expert on seed 1003: the driver went away" in r.stderr
    episodes = [json.loads(line) for line in open(tmp_path / "episodes.jsonl")]
    assert [(e["seed"], e["steps"]) for e in episodes] == [(1000, 10)]
    assert "Stopped early**: expert on seed 1003" in (tmp_path / "summary.md").read_text()


RENDER_FIRST_FRAMES = """
import hashlib
from ppgeo_sim.world import World, WorldConfig
w = World(WorldConfig(max_steps=5))
obs = w.reset(100)
digests = [hashlib.sha256(obs.frame_bgr.tobytes()).hexdigest()]
for _ in range(2):
    obs, _ = w.step([0.0, 0.5])
    digests.append(hashlib.sha256(obs.frame_bgr.tobytes()).hexdigest())
w.close()
print(" ".join(digests))
"""


def test_rendering_neither_reads_nor_writes_a_model_cache(tmp_path):
    """panda3d caches models and driver-compressed textures under $XDG_CACHE_HOME/panda3d, and a
    frame rendered from an older cache differed from a fresh one: the world must not use one.
    Two fresh processes on one cache folder render the same first frames and leave it empty."""
    env = dict(CLEAN_ENV, PYTHONPATH=SIM, XDG_CACHE_HOME=str(tmp_path))
    runs = [subprocess.run([sys.executable, "-c", RENDER_FIRST_FRAMES], env=env, capture_output=True, text=True,
                           timeout=300) for _ in range(2)]
    for r in runs:
        assert r.returncode == 0, r.stderr[-3000:]
    digests = [r.stdout.split()[-3:] for r in runs]
    assert digests[0] == digests[1]
    cache = tmp_path / "panda3d"
    assert not cache.exists() or list(cache.iterdir()) == [], "panda3d wrote a model cache"


RENDER_AFTER = """
import sys
import numpy as np
from ppgeo_sim.world import World, WorldConfig
frame = None
for seed in [int(s) for s in sys.argv[1].split(",") if s]:
    w = World(WorldConfig(max_steps=5))
    frame = w.reset(seed).frame_bgr
    w.close()
np.save(sys.argv[2], frame)
"""


def test_a_maps_frames_do_not_depend_on_the_maps_rendered_before_it(tmp_path):
    """eval builds a fresh MetaDrive per episode in one process, collect resets one: map 1006's
    first frame is the same whether the process rendered it first, or after map 1000 in another
    env. (panda3d's texture pool once made every env after a process's first render the road's
    asphalt otherwise: 62 % of the pixels differed, by up to 156 levels.) A pixel or two where a
    lane line's edge meets the road may still differ."""
    frames = {}
    for name, seeds in (("first", "1006"), ("after", "1000,1006")):
        r = subprocess.run([sys.executable, "-c", RENDER_AFTER, seeds, str(tmp_path / f"{name}.npy")],
                           env=dict(CLEAN_ENV, PYTHONPATH=SIM), capture_output=True, text=True, timeout=300)
        assert r.returncode == 0, r.stderr[-3000:]
        frames[name] = np.load(tmp_path / f"{name}.npy").astype(int)
    differ = int((np.abs(frames["first"] - frames["after"]).max(axis=2) > 0).sum())
    assert differ <= 4, f"{differ} of {frames['first'].shape[0] * frames['first'].shape[1]} pixels differ"
