"""ppgeo-rt's control message <-> MetaDrive's action, in one place.

- Steering: ppgeo-rt publishes CILRS's convention (CARLA's): steer in [-1, 1], positive turns
  RIGHT. MetaDrive's action[0] is positive to the LEFT. Both are fractions of full lock, so the
  mapping is a sign flip and nothing else: metadrive_steer = -steer.
- Pedals: ppgeo-rt publishes throttle and brake in [0, 1]; MetaDrive has one pedal in [-1, 1]
  (positive accelerates, negative brakes): pedal = throttle - brake.
"""


def _clip(x: float, lo: float = -1.0, hi: float = 1.0) -> float:
    return min(max(float(x), lo), hi)


def to_metadrive(steer: float, throttle: float, brake: float) -> list:
    return [_clip(-steer), _clip(throttle - brake)]


def from_metadrive(action) -> dict:
    """MetaDrive's [steer (left +), pedal] as ppgeo-rt's steer (right +), throttle, brake."""
    steer, pedal = _clip(action[0]), _clip(action[1])
    return {"steer": -steer, "throttle": max(pedal, 0.0), "brake": max(-pedal, 0.0)}
