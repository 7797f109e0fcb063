"""MetaDrive, headless on the CPU and deterministic: one ego car on a seeded procedural map, its
front camera rendered at a native size larger than the network input, and what each step needs
from the simulator (camera frame, speed, pose, route progress, lane offset, outcome).

MetaDrive 0.3.0.1's defaults render at about 2 frames per second on 2 cores. The settings here
(no multisampling, no global light or terrain, no render thread, every render target but the
front camera switched off) bring 640x360 to about 8.
"""
import math
import random
from dataclasses import dataclass

import numpy as np

PHYSICS_DT_S = 0.02
_ENVS_STARTED = 0   # MetaDrive envs this process has built


def _configure_panda3d():
    # Before MetaDrive's engine exists: the headless EGL display, and no multisampling (its class
    # body asks for 8 samples; later settings override earlier ones).
    from panda3d.core import loadPrcFileData
    import metadrive.engine.core.engine_core  # noqa: F401  (its class body loads its own settings first)
    import metadrive.engine.core.our_pbr as our_pbr
    # No model cache: panda3d keeps loaded models and (driver-compressed) textures in
    # ~/.cache/panda3d, and a frame rendered from an older cache differed from a fresh one by up to
    # 20 levels, so an episode depended on what had run on the machine before.
    for line in ("load-display p3headlessgl", "framebuffer-multisample 0", "multisamples 0",
                 "audio-library-name null", "notify-level warning", "notify-level-device fatal",
                 "model-cache-dir", "model-cache-textures 0"):
        loadPrcFileData("", line)
    if not getattr(our_pbr.OurPipeline, "_ppgeo_no_msaa", False):
        init = our_pbr.OurPipeline.__init__

        def no_msaa(self, *args, **kwargs):
            kwargs["msaa_samples"] = 0  # MetaDrive passes 16 for its tone-mapping buffer
            init(self, *args, **kwargs)
        our_pbr.OurPipeline.__init__ = no_msaa
        our_pbr.OurPipeline._ppgeo_no_msaa = True


def seed_globals(seed: int) -> None:
    """MetaDrive 0.3.0.1 draws lane-line heights and sidewalk thickness from numpy's and Python's
    global generators, unseeded: seed both before the env exists and before every reset."""
    np.random.seed(seed)
    random.seed(seed)


@dataclass
class WorldConfig:
    width: int = 640
    height: int = 360
    map_blocks: int = 3          # blocks of MetaDrive's procedural map (random per seed)
    traffic_density: float = 0.0
    max_steps: int = 400         # steps before the episode ends as a timeout
    decision_repeat: int = 5     # physics steps per step (0.02 s each)


@dataclass
class Observation:
    frame_bgr: np.ndarray        # HxWx3 uint8, BGR, rows top to bottom
    speed_mps: float
    position: tuple              # (x, y) metres, MetaDrive's map frame
    heading: float               # rad, MetaDrive's map frame (grows as the car turns right)
    lateral_m: float             # signed offset from the centre of the current lane, left positive
    route_completion: float      # 0..1 along the planned route
    command: str                 # LEFT / RIGHT / STRAIGHT / LANE_FOLLOW


class World:
    """One MetaDrive env; `reset(seed)` starts an episode on map `seed`."""

    def __init__(self, cfg: WorldConfig):
        _configure_panda3d()
        # panda3d's pools keep the textures and models an earlier env of this process loaded, and
        # MetaDrive re-applies its settings to them (sRGB, mipmapped filtering) as if they were
        # fresh: a later env then renders the road's asphalt sharper and aliased (62 % of a
        # frame's pixels differed, by up to 156 levels). Emptied, every later env loads what the
        # first one of a process did, so a map's frames do not depend on what ran before it.
        global _ENVS_STARTED
        if _ENVS_STARTED:
            from panda3d.core import ModelPool, TexturePool
            TexturePool.release_all_textures()
            ModelPool.release_all_models()
        _ENVS_STARTED += 1
        from metadrive import MetaDriveEnv
        self.cfg = cfg
        self.env = MetaDriveEnv(dict(
            use_render=False, image_observation=True, multi_thread_render=False,
            vehicle_config=dict(image_source="rgb_camera", rgb_camera=(cfg.width, cfg.height),
                                stack_size=1),
            global_light=False, show_terrain=False, show_interface=False,
            start_seed=0, environment_num=1_000_000, map=cfg.map_blocks,
            traffic_density=cfg.traffic_density, horizon=None,
            decision_repeat=cfg.decision_repeat, physics_world_step_size=PHYSICS_DT_S,
            out_of_route_done=False,
            # Textures as their files hold them: no lossy compression by the GL driver (which,
            # without the cache, would be redone at every start and takes longer than the load).
            disable_model_compression=True,
        ))
        self._outputs_pruned = False
        self.step_s = cfg.decision_repeat * PHYSICS_DT_S
        self.steps = 0

    # -- episode -------------------------------------------------------------------------------

    def reset(self, seed: int) -> Observation:
        seed_globals(seed)
        obs = self.env.reset(force_seed=seed)
        if not self._outputs_pruned:
            self._prune_render_targets()
            # The pruned outputs held the first frame: render once more so it is the camera's.
            obs = self.env.reset(force_seed=seed)
        self.steps = 0
        self.done_reason = None
        from .navigation import Route
        self.route = Route(self.vehicle)
        return self._observe(obs)

    def step(self, metadrive_action) -> tuple:
        """Apply [steer (left +), pedal (throttle +, brake -)] for one step; returns the new
        observation and the outcome: None while driving, else arrived / crash / out_of_road /
        timeout."""
        obs, _, done, info = self.env.step(np.asarray(metadrive_action, dtype=np.float64))
        self.steps += 1
        self.applied = [float(v) for v in info["raw_action"]]  # as MetaDrive took it
        outcome = None
        if info.get("arrive_dest"):
            outcome = "arrived"
        elif info.get("crash_vehicle") or info.get("crash_object") or info.get("crash_building") or info.get("crash"):
            outcome = "crash"
        elif info.get("out_of_road"):
            outcome = "out_of_road"
        elif done:
            outcome = "other"
        elif self.steps >= self.cfg.max_steps:
            outcome = "timeout"
        return self._observe(obs), outcome

    def close(self):
        self.env.close()

    # -- state ---------------------------------------------------------------------------------

    @property
    def vehicle(self):
        return self.env.vehicle

    def _observe(self, obs) -> Observation:
        img = obs["image"][..., -1]  # float32 BGR in [0,1], exactly u8 / 255
        frame = np.rint(img * 255.0).astype(np.uint8)
        v = self.vehicle
        lane = v.lane
        _, lat = lane.local_coordinates(v.position)
        pos = (float(v.position[0]), float(v.position[1]))
        return Observation(
            frame_bgr=frame, speed_mps=float(v.speed), position=pos, heading=float(v.heading_theta),
            lateral_m=float(-lat),  # MetaDrive's lateral axis points to the right of the lane
            route_completion=self.route.completion(v), command=self.route.command(v))

    def _prune_render_targets(self):
        # Only the front camera's two buffers (scene + tone map, both at the camera's size) are
        # needed; the 1x1 main window, its filter buffer and the 84x84 helper cameras cost most
        # of the frame time.
        for out in self.env.engine.graphicsEngine.getWindows():
            if (out.getXSize(), out.getYSize()) != (self.cfg.width, self.cfg.height):
                out.setActive(False)
        self._outputs_pruned = True

    def lanes_polylines(self):
        """Every lane of the map as a polyline of its centre (for the path plot)."""
        graph = self.env.current_map.road_network.graph
        return [_polyline(lane) for a in graph for b in graph[a] for lane in graph[a][b]]

    def route_polylines(self):
        return [_polyline(lane) for lane in self.route.lanes]


def _polyline(lane, step_m: float = 2.0) -> np.ndarray:
    n = max(2, int(lane.length / step_m) + 1)
    return np.array([lane.position(s, 0.0)[:2] for s in np.linspace(0.0, lane.length, n)])


def wrap_angle(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi
