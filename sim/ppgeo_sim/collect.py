"""Expert data for training: MetaDrive's IDM expert drives seeded episodes and every step is
saved as the training step reads it.

Behaviour cloning of a driver that never left the lane centre cannot recover from its own drift,
so from step NOISE_FREE_STEPS on, a perturbation of the applied steering starts with probability
`noise_prob` per step and lasts `noise_steps` steps, while the label stays the expert's
corrective action at the state the perturbation produced.

With a policy as the driver (DAgger), the policy drives and the expert only labels: the data then
holds the states the policy itself reaches, its drift included, each labelled with what the
expert would do there. Where the car strays beyond `takeover_m` from its lane's centre, the
expert takes over until it is back within a quarter of that, so an episode goes on past the
policy's mistakes instead of ending at the first.

Layout, per episode `episode_<seed>/`:
  native/<step>.jpg   the camera render at its native size (JPEG, quality 95)
  ppgeo/<step>.png    the 320x180 PPGeo frame (the export's resize, lossless)
  steps.jsonl         one line per step: frame names, speed, command, the expert's action (the
                      label, ppgeo-rt's convention: steer + right), the applied action, whether
                      it was perturbed, who drove (expert or policy), the pose (x, y metres,
                      heading rad, MetaDrive's map frame), the offset from the lane's centre
                      (metres, left +), route completion
and `camera.json` (the camera's true intrinsics at both sizes, and the step interval) and
`index.json` (episodes, outcomes, frames, timing) at the top, rewritten after every episode
(a collection run again into the same folder skips the seeds it holds).
"""
import json
import math
import os
import time

import numpy as np
from PIL import Image

from . import controls
from .drivers import Expert


def camera_intrinsics(world) -> dict:
    """fx, fy, cx, cy of the rendered camera, from its lens (field of view on both axes; MetaDrive
    sets an aspect ratio of 2, so the pixels are not square at 16:9)."""
    lens = world.vehicle.image_sensors["rgb_camera"].get_lens()
    hfov, vfov = (math.radians(v) for v in lens.getFov())
    w, h = world.cfg.width, world.cfg.height

    def k(width, height):
        return {"width": width, "height": height,
                "fx": width / 2 / math.tan(hfov / 2), "fy": height / 2 / math.tan(vfov / 2),
                "cx": width / 2, "cy": height / 2}
    return {"native": k(w, h), "ppgeo_320x180": k(320, 180), "step_s": world.step_s,
            "fov_deg": [math.degrees(hfov), math.degrees(vfov)]}


NOISE_FREE_STEPS = 20   # the car first gets up to speed in its lane


def collect(world, seeds, out: str, noise_prob: float = 0.05, noise_steps: int = 5, noise_std: float = 0.2,
            driver=None, takeover_m: float = 0.5, log=print) -> dict:
    """driver: None (the expert drives) or a policy driver of drivers.py (DAgger)."""
    os.makedirs(out, exist_ok=True)
    index = {"episodes": [], "noise": {"prob": noise_prob, "steps": noise_steps, "std": noise_std}}
    if driver is not None:
        if not takeover_m > 0:
            raise ValueError(f"takeover offset {takeover_m} m: expected a positive distance from the lane's centre")
        index["driver"] = {"name": getattr(driver, "label", driver.name), "takeover_m": takeover_m}
    t_start, cpu_s, frames = time.monotonic(), 0.0, 0
    index_path = os.path.join(out, "index.json")
    if os.path.isfile(index_path):  # resume: keep the episodes an earlier run finished
        with open(index_path) as f:
            done = json.load(f)
        if done.get("noise") != index["noise"] or done.get("driver") != index.get("driver"):
            raise ValueError(f"{out} holds episodes collected with other settings (noise {done.get('noise')}, "
                             f"driver {done.get('driver')}); give another --out")
        index = done
        frames, cpu_s = index.get("frames", 0), index.get("cpu_s", 0.0)
        finished = {e["seed"] for e in index["episodes"]}
        if finished & set(seeds):
            log(f"collect: resuming {out}: seeds {sorted(finished & set(seeds))} are done")
        seeds = [s for s in seeds if s not in finished]
    for n, seed in enumerate(seeds):
        ep_dir = os.path.join(out, f"episode_{seed}")
        for sub in ("native", "ppgeo"):
            os.makedirs(os.path.join(ep_dir, sub), exist_ok=True)
        obs = world.reset(seed)
        cpu0 = time.process_time()  # from here: rendering, physics, expert, encoding, writing
        if n == 0:
            with open(os.path.join(out, "camera.json"), "w") as f:
                json.dump(camera_intrinsics(world), f, indent=1)
        expert = Expert(world, seed)
        if driver is not None:
            driver.start_episode(world)
        rng = np.random.default_rng(seed)
        noise_left, noise = 0, 0.0
        expert_drives = driver is None
        outcome, rows = None, []
        while outcome is None:
            label = expert.act()
            acting = label
            if driver is not None:
                if expert_drives and abs(obs.lateral_m) <= takeover_m / 4:
                    expert_drives = False
                elif not expert_drives and abs(obs.lateral_m) > takeover_m:
                    expert_drives = True
                if not expert_drives:  # the policy is asked only where its control is applied
                    acting = driver.control(obs, label)
            if noise_left == 0 and world.steps >= NOISE_FREE_STEPS and rng.random() < noise_prob:
                noise_left, noise = noise_steps, float(rng.normal(0.0, noise_std))
            steer = acting["steer"] + (noise if noise_left else 0.0)
            perturbed = noise_left > 0
            noise_left = max(0, noise_left - 1)
            name = f"{world.steps:06d}"
            rgb = np.ascontiguousarray(obs.frame_bgr[..., ::-1])
            Image.fromarray(rgb).save(os.path.join(ep_dir, "native", name + ".jpg"), quality=95)
            Image.fromarray(rgb).resize((320, 180), Image.BILINEAR).save(os.path.join(ep_dir, "ppgeo", name + ".png"))
            applied = {"steer": steer, "throttle": acting["throttle"], "brake": acting["brake"]}
            action = controls.to_metadrive(steer, applied["throttle"], applied["brake"])
            rows.append({"step": world.steps, "native": f"native/{name}.jpg", "ppgeo": f"ppgeo/{name}.png",
                         "speed_mps": obs.speed_mps, "command": obs.command, "expert": label,
                         "applied": applied, "perturbed": perturbed,
                         "driver": "expert" if expert_drives else "policy", "x": obs.position[0], "y": obs.position[1],
                         "heading": obs.heading, "lateral_m": obs.lateral_m,
                         "route_completion": obs.route_completion})
            obs, outcome = world.step(action)
        with open(os.path.join(ep_dir, "steps.jsonl"), "w") as f:
            for r in rows:
                f.write(json.dumps(r) + "\n")
        frames += len(rows)
        cpu_s += time.process_time() - cpu0
        by_policy = sum(r["driver"] == "policy" for r in rows)
        index["episodes"].append({"seed": seed, "dir": f"episode_{seed}", "frames": len(rows), "outcome": outcome,
                                  "perturbed": sum(r["perturbed"] for r in rows), "policy_driven": by_policy})
        who = f", {by_policy} driven by the policy" if driver is not None else ""
        log(f"collect seed {seed}: {outcome}, {len(rows)} frames{who} [{n + 1}/{len(seeds)}; "
            f"{frames / max(cpu_s / 60, 1e-9):.0f} frames per CPU-minute]")
        # After every episode: an interrupted collection keeps what it finished.
        index.update(frames=frames, wall_s=round(time.monotonic() - t_start, 1), cpu_s=round(cpu_s, 1),
                     frames_per_cpu_minute=round(frames / (cpu_s / 60), 1) if cpu_s > 0 else None)
        with open(index_path + ".tmp", "w") as f:
            json.dump(index, f, indent=1)
        os.replace(index_path + ".tmp", index_path)
    return index
