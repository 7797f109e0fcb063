"""The accuracy bound a reduced-precision path (int8, bf16) must meet against fp32.

Written once, by the export, into manifest.json as `accuracy_bound`; the runtime reads it from
there. |steer|, throttle and brake within `control`, waypoints within `waypoints_m` metres,
DepthNet's median relative depth error within `depth_median_rel`.
"""
from __future__ import annotations

BOUND = {"control": 0.02, "waypoints_m": 0.1, "depth_median_rel": 0.02}


def within_bound(worst: dict[str, float]) -> bool:
    """Whether every bounded quantity of `worst` is within BOUND."""
    return all(worst[k] <= v for k, v in BOUND.items())
