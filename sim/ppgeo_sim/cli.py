"""python -m ppgeo_sim: ppgeo-rt in closed loop in MetaDrive.

  eval     drive seeded episodes with one or more drivers; metrics, logs, table and pictures
  collect  the IDM expert drives (with injected steering noise); a dataset for training
  compare  one table and plot over several eval folders (policies x drivers, paired with torch)
"""
import argparse
import json
import os
import sys
import time

from . import report

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
DEFAULT_PPGEO = os.path.expanduser("~/.cache/ppgeo-rt/target/release/ppgeo")


def log(msg: str) -> None:
    print(f"[ppgeo-sim] {msg}", file=sys.stderr, flush=True)


def seeds_of(a) -> list:
    if a.seeds:
        return [int(s) for s in a.seeds.split(",")]
    return list(range(a.seed_start, a.seed_start + a.episodes))


def add_world_args(p, seed_start: int):
    p.add_argument("--episodes", type=int, default=3, help="episodes per driver (default 3)")
    p.add_argument("--seed-start", type=int, default=seed_start, help=f"first map seed (default {seed_start})")
    p.add_argument("--seeds", default="", help="comma-separated map seeds (instead of --episodes/--seed-start)")
    p.add_argument("--width", type=int, default=640, help="camera width rendered (default 640)")
    p.add_argument("--height", type=int, default=360, help="camera height rendered (default 360)")
    p.add_argument("--step-s", type=float, default=0.1,
                   help="simulated seconds per step, a multiple of 0.02 (default 0.1: 10 Hz)")
    p.add_argument("--max-steps", type=int, default=300, help="steps before a timeout (default 300)")
    p.add_argument("--traffic", type=float, default=0.0, help="MetaDrive traffic density (default 0: none)")
    p.add_argument("--map-blocks", type=int, default=3, help="blocks per procedural map (default 3)")
    p.add_argument("--out", required=True, help="output folder")


def add_driver_args(p):
    """What the policy drivers (daemon, torch, ort) need."""
    p.add_argument("--models", default="models", help="the exported models folder (default models)")
    p.add_argument("--checkpoint", action="append", default=[],
                   help="torch: the checkpoints the models were exported from (as given to ppgeo_export)")
    p.add_argument("--torch-python", default=os.path.join(REPO, ".venv", "bin", "python"),
                   help="torch: a Python with torch and ppgeo_export (default the repository's .venv)")
    p.add_argument("--ppgeo", default=os.environ.get("PPGEO_BIN", DEFAULT_PPGEO), help="the ppgeo binary")
    p.add_argument("--mode", choices=["lockstep", "realtime"], default="lockstep",
                   help="lockstep: the sim waits for each frame's control (deterministic); realtime: it does not")
    p.add_argument("--rate-hz", type=float, default=10.0, help="the daemon's tick rate (default 10)")
    p.add_argument("--conv", default="auto", help="the daemon's models.conv: auto, int8, bf16, fp32, tract")
    p.add_argument("--threads", type=int, default=1, help="the daemon's models.threads (default 1)")
    p.add_argument("--lane-every", type=int, default=0, help="the daemon's loop.lane_every (default 0: off)")


def make_world(a):
    from .world import PHYSICS_DT_S, World, WorldConfig
    t0 = time.monotonic()
    world = World(WorldConfig(width=a.width, height=a.height, map_blocks=a.map_blocks,
                              traffic_density=a.traffic, max_steps=a.max_steps,
                              decision_repeat=max(1, round(a.step_s / PHYSICS_DT_S))))
    log(f"MetaDrive {a.width}x{a.height} ready in {time.monotonic() - t0:.1f} s")
    return world


def cmd_eval(a) -> int:
    from . import drivers
    from .episode import run_episode
    out = report.ensure_dir(a.out)
    seeds = seeds_of(a)
    episodes_rows, step_rows, summaries = [], [], {}
    maps, driven = {}, {}   # the pictured seeds: their lanes and route, and every driver's episode
    total = len(seeds) * len(a.driver)
    done, t_start = 0, time.monotonic()
    failure = None   # a driver that failed ends the run; what finished before it is still written
    for name in a.driver:
        workdir = os.path.join(out, f"{name}-{a.mode}-{a.conv}" if name == "daemon" else name)
        driver = drivers.make(name, a, workdir, a.width, a.height)
        label = getattr(driver, "label", name)
        rows, latencies = [], []
        try:
            for seed in seeds:
                # A fresh MetaDrive per episode: a reset keeps some of the physics' state from
                # the episode before (the same map then drives differently after step 20 or
                # so), and a driver's episode must not depend on what ran before it.
                world = make_world(a)
                t0 = time.monotonic()
                try:
                    ep = run_episode(world, driver, seed,
                                     strip_every=a.strip_every if seed in seeds[:a.plots] else 0)
                    if seed in seeds[:a.plots] and seed not in maps:
                        maps[seed] = (world.lanes_polylines(), world.route_polylines())
                finally:
                    world.close()
                row = dict(ep.metrics(), driver=label)
                timing = {"wall_s": round(time.monotonic() - t0, 2)}
                if name == "daemon":
                    latencies += driver.latencies_ms()
                    timing.update(driver.episode_timing())
                row["timing"] = timing
                rows.append(row)
                step_rows += [dict(vars(s), seed=seed, driver=label) for s in ep.steps]
                if seed in seeds[:a.plots]:
                    driven.setdefault(seed, []).append((label, ep))
                    report.plot_strip(os.path.join(out, f"strip_{label}_seed{seed}.png"), ep.strip,
                                      f"seed {seed}: {label}, steer as published (+ right)")
                done += 1
                eta = (time.monotonic() - t_start) / done * (total - done)
                log(f"{label} seed {seed}: {row['outcome']}, route {row['route_completion']:.0%}, "
                    f"{row['steps']} steps in {timing['wall_s']} s  [{done}/{total}, ETA {eta:.0f} s]")
        except drivers.DriverError as exc:
            failure = f"{label} on seed {seed}: {exc}"
        finally:
            driver.close()
        if rows:
            summaries[label] = dict(report.summary(rows),
                                    latency_ms=report.percentiles(latencies) if name == "daemon" else None)
        episodes_rows += rows
        if failure:
            break
    for seed, eps in driven.items():
        report.plot_path(os.path.join(out, f"path_seed{seed}.png"), *maps[seed], eps, f"map seed {seed}")
    report.write_jsonl(os.path.join(out, "episodes.jsonl"), episodes_rows)
    report.write_jsonl(os.path.join(out, "steps.jsonl"), step_rows)
    with open(os.path.join(out, "summary.json"), "w") as f:
        json.dump(summaries, f, indent=1, sort_keys=True)
    lines = [report.TABLE_HEAD] + [report.table(k, v, v.get("latency_ms")) for k, v in summaries.items()]
    with open(os.path.join(out, "summary.md"), "w") as f:
        f.write(f"Seeds {seeds}, {a.width}x{a.height}, max {a.max_steps} steps, traffic {a.traffic}\n\n")
        if failure:
            f.write(f"**Stopped early**: {failure}\n\n")
        f.write("\n".join(lines) + "\n")
    print("\n".join(lines))
    if failure:
        log(f"error: {failure}")
        log(f"the {len(episodes_rows)} episode(s) finished before it are in {out}")
        return 1
    return 0


def cmd_collect(a) -> int:
    from . import drivers
    from .collect import collect
    driver = None
    if a.driver != "expert":
        driver = drivers.make(a.driver, a, os.path.join(report.ensure_dir(a.out), f"driver-{a.driver}"),
                              a.width, a.height)
    try:
        collect(make_world(a), seeds_of(a), a.out, noise_prob=a.noise_prob, noise_steps=a.noise_steps,
                noise_std=a.noise_std, driver=driver, takeover_m=a.takeover_m, log=log)
    finally:
        if driver is not None:
            driver.close()
    return 0


def cmd_compare(a) -> int:
    evals = []
    for item in a.eval:
        label, sep, folder = item.partition("=")
        if not sep or not label:
            raise ValueError(f"--eval {item!r}: expected POLICY=FOLDER")
        if not os.path.isfile(os.path.join(folder, "episodes.jsonl")):
            raise FileNotFoundError(f"--eval {item!r}: no episodes.jsonl in {folder}: run ppgeo_sim eval --out {folder}")
        evals.append((label, folder))
    md, rows = report.compare(evals)
    out = report.ensure_dir(a.out)
    with open(os.path.join(out, "closed_loop.md"), "w") as f:
        f.write(md)
    report.plot_compare(os.path.join(out, "closed_loop.png"), rows, a.title)
    print(md, end="")
    return 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m ppgeo_sim", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    # Evaluation maps (from 1000) are held out from the collected training maps (from 0).
    e = sub.add_parser("eval", help="closed-loop episodes with one or more drivers")
    add_world_args(e, 1000)
    e.add_argument("--driver", action="append", choices=["daemon", "torch", "ort", "expert"],
                   help="daemon: ppgeo-rt over iceoryx2 + zenoh; torch: the export's torch networks, no daemon; "
                        "ort: the fp32 ONNX files on onnxruntime, no daemon; expert: MetaDrive's IDM. "
                        "Repeat for several (default daemon)")
    add_driver_args(e)
    e.add_argument("--plots", type=int, default=2, help="episodes per driver with pictures (default 2)")
    e.add_argument("--strip-every", type=int, default=15, help="steps between the strip's frames (default 15)")
    c = sub.add_parser("collect", help="record the IDM expert's episodes as a training dataset")
    add_world_args(c, 0)
    c.add_argument("--noise-prob", type=float, default=0.05,
                   help="chance per step to start a steering perturbation (default 0.05)")
    c.add_argument("--noise-steps", type=int, default=5, help="steps a perturbation lasts (default 5)")
    c.add_argument("--noise-std", type=float, default=0.2, help="perturbation steer, standard deviation (default 0.2)")
    c.add_argument("--driver", choices=["expert", "daemon", "torch", "ort"], default="expert",
                   help="who drives while the expert labels every step (default expert). A policy's driver "
                        "records the states the policy itself reaches, labelled with the expert's action "
                        "there (DAgger); the expert takes over beyond --takeover-m")
    c.add_argument("--takeover-m", type=float, default=0.5,
                   help="a policy driver: the expert drives from this lateral offset from the lane centre "
                        "until the car is back within a quarter of it (default 0.5: on the outer lane the car "
                        "leaves the road at about 0.9)")
    add_driver_args(c)
    m = sub.add_parser("compare", help="one table and plot over several eval folders")
    m.add_argument("--eval", action="append", required=True, metavar="POLICY=FOLDER",
                   help="an eval run's output folder and the policy's name in the table (repeatable)")
    m.add_argument("--title", default="closed loop, held-out maps", help="the plot's title")
    m.add_argument("--out", required=True, help="folder for closed_loop.md and closed_loop.png")
    a = p.parse_args(argv)
    if a.cmd == "eval":
        a.driver = a.driver or ["daemon"]
    try:
        return {"eval": cmd_eval, "collect": cmd_collect, "compare": cmd_compare}[a.cmd](a)
    except KeyboardInterrupt:
        return 130
    except Exception as exc:  # noqa: BLE001 - one clear line for the user, not a traceback
        from .drivers import DriverError
        if isinstance(exc, (DriverError, ValueError, FileNotFoundError)):
            log(f"error: {exc}")
            return 1
        raise
