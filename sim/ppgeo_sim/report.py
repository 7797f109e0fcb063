"""What an evaluation leaves behind: JSON lines, a markdown table, and the pictures a person
looks at (the driven path over the map, a strip of camera frames with the published steer)."""
import json
import os

import numpy as np


def write_jsonl(path: str, rows) -> None:
    with open(path, "w") as f:
        for r in rows:
            f.write(json.dumps(r, sort_keys=True) + "\n")


def percentiles(values, ps=(50, 90, 99)) -> dict:
    if not values:
        return {"n": 0}
    v = np.asarray(values)
    out = {"n": int(v.size), "min": round(float(v.min()), 2), "max": round(float(v.max()), 2)}
    for p in ps:
        out[f"p{p}"] = round(float(np.percentile(v, p)), 2)
    return out


def summary(rows: list) -> dict:
    """Mean and spread of the per-episode metrics of one driver."""
    rc = np.array([r["route_completion"] for r in rows])
    outcomes = {}
    for r in rows:
        outcomes[r["outcome"]] = outcomes.get(r["outcome"], 0) + 1
    return {
        "episodes": len(rows),
        "route_completion_mean": round(float(rc.mean()), 4) if len(rc) else 0.0,
        "route_completion_std": round(float(rc.std()), 4) if len(rc) else 0.0,
        "success_rate": round(outcomes.get("arrived", 0) / max(len(rows), 1), 3),
        "outcomes": outcomes,
        "distance_m_mean": round(float(np.mean([r["distance_m"] for r in rows])), 1) if rows else 0.0,
        "mean_speed_mps": round(float(np.mean([r["mean_speed_mps"] for r in rows])), 2) if rows else 0.0,
        "mean_abs_lateral_m": round(float(np.mean([r["mean_abs_lateral_m"] for r in rows])), 3) if rows else 0.0,
        "mean_abs_steer_vs_expert": round(float(np.mean([r["mean_abs_steer_vs_expert"] for r in rows])), 4)
        if rows else 0.0,
    }


def table(label: str, s: dict, latency: dict | None) -> str:
    lat = f"{latency['p50']} / {latency['p99']}" if latency and latency.get("n") else "-"
    oc = ", ".join(f"{k} {v}" for k, v in sorted(s["outcomes"].items()))
    return (f"| {label} | {s['episodes']} | {s['route_completion_mean']:.3f} ± {s['route_completion_std']:.3f} | "
            f"{s['success_rate']:.2f} | {oc} | {s['distance_m_mean']} | {s['mean_speed_mps']} | "
            f"{s['mean_abs_lateral_m']} | {s['mean_abs_steer_vs_expert']} | {lat} |")


TABLE_HEAD = ("| driver | episodes | route completion (mean ± sd) | success | outcomes | distance m | "
              "speed m/s | abs lateral m | abs steer - expert | latency ms p50 / p99 |\n"
              "|---|---|---|---|---|---|---|---|---|---|")


def plot_path(path: str, lanes, route, episodes, title: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(7, 7), dpi=90)
    for line in lanes:
        ax.plot(line[:, 0], -line[:, 1], color="0.75", lw=0.8)   # -y: as seen from above
    for i, line in enumerate(route):
        ax.plot(line[:, 0], -line[:, 1], color="tab:cyan", lw=5, alpha=0.35, label="route" if i == 0 else None)
    for label, ep in episodes:
        xy = np.array([(s.x, s.y) for s in ep.steps])
        if len(xy):
            ax.plot(xy[:, 0], -xy[:, 1], lw=2, label=f"{label}: {ep.outcome}, {ep.route_completion:.0%} of route")
            ax.plot(xy[0, 0], -xy[0, 1], "go")
            ax.plot(xy[-1, 0], -xy[-1, 1], "rx")
    ax.set_aspect("equal")
    ax.set_title(title)
    ax.set_xlabel("x m")
    ax.set_ylabel("y m")
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_strip(path: str, strip, title: str, cols: int = 4) -> None:
    """Camera frames with the command given and the steer the driver published on them (+ right),
    as an arrow."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    strip = strip[: cols * 2]
    if not strip:
        return
    rows = -(-len(strip) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 2.2 * rows), dpi=90, squeeze=False)
    for ax in axes.flat:
        ax.axis("off")
    for ax, (step, frame, steer, command) in zip(axes.flat, strip):
        h, w, _ = frame.shape
        ax.imshow(frame[..., ::-1])
        ax.annotate("", xy=(w / 2 + steer * w / 2.5, h * 0.78), xytext=(w / 2, h * 0.78),
                    arrowprops=dict(arrowstyle="->", color="yellow", lw=3))
        ax.set_title(f"step {step}, {command}: steer {steer:+.2f}", fontsize=9)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def ensure_dir(path: str) -> str:
    os.makedirs(path, exist_ok=True)
    return path


def read_jsonl(path: str) -> list:
    with open(path) as f:
        return [json.loads(line) for line in f if line.strip()]


def compare(evals) -> tuple:
    """One table over several evaluation folders: evals is [(policy label, folder)], each folder
    an `eval` run's output. Drivers other than torch are paired with the torch reference of the
    same policy on the same seeds: the difference of their route completion, in percentage points.
    A second table sets every other policy against the first, driver by driver, on the same seeds.
    Returns (markdown, rows) where rows are (policy, driver, [route completion per episode])."""
    groups = []         # (policy, driver label, episode rows), in the order given
    rc = {}             # (policy, driver label) -> {seed: route completion}, over every folder
    for policy, folder in evals:
        by_driver = {}
        for r in read_jsonl(os.path.join(folder, "episodes.jsonl")):
            by_driver.setdefault(r["driver"], []).append(r)
            rc.setdefault((policy, r["driver"]), {})[r["seed"]] = r["route_completion"]
        groups += [(policy, d, rs) for d, rs in by_driver.items()]
    order = {"torch": 0}
    groups.sort(key=lambda g: ([p for p, _ in evals].index(g[0]), order.get(g[1], 1), g[1]))
    lines = ["| policy | driver | episodes | route completion (mean ± sd) | vs torch, points (mean ± sd) | "
             "outcomes | distance m | speed m/s | abs lateral m | abs steer - expert |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    rows = []
    for policy, driver, rs in groups:
        s = summary(rs)
        ref = rc.get((policy, "torch"), {})
        paired = [100.0 * (r["route_completion"] - ref[r["seed"]]) for r in rs if r["seed"] in ref]
        vs = "-" if driver == "torch" or not paired else _points(paired)
        oc = ", ".join(f"{k} {v}" for k, v in sorted(s["outcomes"].items()))
        lines.append(f"| {policy} | {driver} | {s['episodes']} | {s['route_completion_mean']:.3f} ± "
                     f"{s['route_completion_std']:.3f} | {vs} | {oc} | {s['distance_m_mean']} | "
                     f"{s['mean_speed_mps']} | {s['mean_abs_lateral_m']} | {s['mean_abs_steer_vs_expert']} |")
        rows.append((policy, driver, [r["route_completion"] for r in rs]))
    return "\n".join(lines) + "\n" + _against_first_policy(groups, rc, evals[0][0]), rows


def _points(diff) -> str:
    """Mean ± sd of differences in percentage points, as the tables print them (never "-0.0")."""
    return f"{round(float(np.mean(diff)), 1) + 0.0:+.1f} ± {np.std(diff):.1f}"


def _against_first_policy(groups, rc, first: str) -> str:
    """Every other policy against the first one, driver by driver, paired by seed (`rc`: compare's
    route completion per policy, driver and seed): whether, say, pre-training beat random
    initialisation on the same maps, with the spread over them. Empty when only one policy was
    given."""
    lines = []
    for policy, driver, _ in groups:
        if policy == first or (first, driver) not in rc:
            continue
        ref, own = rc[(first, driver)], rc[(policy, driver)]
        diff = [100.0 * (own[s] - ref[s]) for s in sorted(own) if s in ref]
        if not diff:
            continue
        better, worse = sum(d > 0 for d in diff), sum(d < 0 for d in diff)
        lines.append(f"| {policy} | {driver} | {len(diff)} | {_points(diff)} | "
                     f"{better} / {worse} / {len(diff) - better - worse} |")
    if not lines:
        return ""
    return (f"\nAgainst {first}, the same driver on the same maps (route completion, points):\n\n"
            f"| policy | driver | maps | vs {first}, points (mean ± sd) | maps better / worse / equal |\n"
            "|---|---|---|---|---|\n" + "\n".join(lines) + "\n")


def plot_compare(path: str, rows, title: str) -> None:
    """Route completion per policy and driver: a bar at the mean, a dot per episode."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(max(5.0, 0.9 * len(rows) + 1.5), 4.5), dpi=90)
    colours = {}
    for i, (policy, driver, rc) in enumerate(rows):
        first = policy not in colours
        c = colours.setdefault(policy, f"C{len(colours)}")
        ax.bar(i, np.mean(rc) if rc else 0.0, color=c, alpha=0.45, label=policy if first else None)
        jitter = np.linspace(-0.25, 0.25, len(rc)) if len(rc) > 1 else np.zeros(len(rc))
        ax.plot(i + jitter, rc, "o", color=c, ms=4)
    # "daemon-lockstep-fp32" a word a line: side by side, the labels would run into each other.
    ax.set_xticks(range(len(rows)), [f"{p}\n" + d.replace("-", "\n") for p, d, _ in rows], fontsize=8)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("route completion")
    ax.set_title(title, fontsize=10)
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
