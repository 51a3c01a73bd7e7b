"""Versions of the built-in tabletop suite (a leaf module: the env builds them, a policy's config
records the one it was trained on, every evaluation file the one it ran on).

- ``v2`` (current): assisted grasp (a weld engages when the fingers squeeze an object both pads touch),
  physics at 60 Hz, gripper opening rate-limited, an external camera that frames the workspace.
- ``v1``: friction grasps only, physics at 240 Hz, the original wide external camera (base v4's suite).
"""

from __future__ import annotations

import math

#: what each version sets: grasp mode, physics rate (Hz), commanded pad-opening rate limit (m/s),
#: external camera (pos, xyaxes, fovy)
SUITES: dict[str, dict] = {
    "v1": {"grasp": "friction", "physics_hz": 240, "finger_speed": math.inf,
           "camera": ("0 -0.58 0.52", "1 0 0 0 0.68 0.73", 58)},
    "v2": {"grasp": "assisted", "physics_hz": 60, "finger_speed": 0.3,
           "camera": ("0 -0.22 0.8", "1 0 0 0 0.9264 0.3765", 49)},
}
SUITE = "v2"  # the current version
LEGACY_SUITE = "v1"  # the suite of a checkpoint whose config names none (made before versions existed)


def check_suite(name: str) -> str:
    if name not in SUITES:
        raise ValueError(f"unknown suite {name!r}; suites: {', '.join(SUITES)}")
    return name
