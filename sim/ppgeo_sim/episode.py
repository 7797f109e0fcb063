"""One closed-loop episode: observe -> driver -> apply, with the metrics a person judges a
driving policy by, and a per-step log that identical runs reproduce bit for bit."""
import zlib
from dataclasses import dataclass, field

import numpy as np

from . import controls
from .drivers import Expert


@dataclass
class StepLog:
    step: int
    frame_seq: int | None
    frame_crc32: int         # of the BGR frame the driver saw: tells a renderer's difference from a driver's
    command: str
    speed_mps: float
    steer: float
    throttle: float
    brake: float
    failsafe: bool
    action: list            # what MetaDrive applied: [steer (left +), pedal]
    expert_steer: float
    x: float
    y: float
    lateral_m: float


@dataclass
class Episode:
    seed: int
    driver: str
    steps: list = field(default_factory=list)
    outcome: str = "timeout"
    route_completion: float = 0.0
    strip: list = field(default_factory=list)   # (step, frame_bgr, steer, command) for the picture

    def metrics(self) -> dict:
        s = self.steps
        xy = np.array([(p.x, p.y) for p in s]) if s else np.zeros((0, 2))
        distance = float(np.sum(np.linalg.norm(np.diff(xy, axis=0), axis=1))) if len(xy) > 1 else 0.0
        steer = np.array([p.steer for p in s])
        expert = np.array([p.expert_steer for p in s])
        lat = np.array([abs(p.lateral_m) for p in s])
        return {
            "seed": self.seed, "driver": self.driver, "outcome": self.outcome,
            "route_completion": round(self.route_completion, 4), "steps": len(s),
            "distance_m": round(distance, 2),
            "mean_speed_mps": round(float(np.mean([p.speed_mps for p in s])), 3) if s else 0.0,
            "mean_abs_lateral_m": round(float(lat.mean()), 3) if s else 0.0,
            "max_abs_lateral_m": round(float(lat.max()), 3) if s else 0.0,
            "mean_abs_steer_vs_expert": round(float(np.abs(steer - expert).mean()), 4) if s else 0.0,
            "failsafe_steps": sum(p.failsafe for p in s),
        }


def run_episode(world, driver, seed: int, strip_every: int = 0) -> Episode:
    obs = world.reset(seed)
    expert = Expert(world, seed)
    driver.start_episode(world)
    ep = Episode(seed=seed, driver=driver.name)
    outcome = None
    while outcome is None:
        # The expert's action at this state, before anyone acts: what the policy is compared
        # with (and what the expert driver applies).
        expert_ctl = expert.act()
        ctl = driver.control(obs, expert_ctl)
        action = controls.to_metadrive(ctl["steer"], ctl["throttle"], ctl["brake"])
        step = world.steps
        if strip_every and step % strip_every == 0:
            ep.strip.append((step, obs.frame_bgr, float(ctl["steer"]), obs.command))
        log = StepLog(
            step=step, frame_seq=ctl.get("frame_seq"), frame_crc32=zlib.crc32(np.ascontiguousarray(obs.frame_bgr)),
            command=obs.command,
            speed_mps=obs.speed_mps, steer=float(ctl["steer"]), throttle=float(ctl["throttle"]),
            brake=float(ctl["brake"]), failsafe=bool(ctl.get("failsafe", False)), action=None,
            expert_steer=float(expert_ctl["steer"]), x=obs.position[0], y=obs.position[1],
            lateral_m=obs.lateral_m)
        obs, outcome = world.step(action)
        log.action = world.applied
        ep.steps.append(log)
        ep.route_completion = obs.route_completion
    ep.outcome = outcome
    if outcome == "arrived":
        ep.route_completion = 1.0
    return ep
