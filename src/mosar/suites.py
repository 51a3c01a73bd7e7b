"""Versions of the built-in tabletop suite (a leaf module: the env builds them, a policy's config
records the one it was trained on, every evaluation file the one it ran on).

- ``v3`` (the newest): v2 with the weld engaging while the gripper is *closing* on an object both pads
  touch (the command drives the pads closer than they are: something blocks them; one control step), as
  OmniGibson's assisted grasp does, instead of only once the command has passed the object's width:
  a round object (the bowls) pinched slightly off-centre was squeezed out before the weld engaged.
  Rendering, physics rate and camera are v2's, so v2 frames are v3 frames.
- ``v2``: assisted grasp (a weld engages when the command squeezes below an object's width and both
  pads touch it), physics at 60 Hz, gripper opening rate-limited, an external camera that frames the
  workspace.
- ``v1`` (the default): friction grasps only, physics at 240 Hz, the original wide external camera: the suite of
  every packaged base (mosar.policy.bases) and of every study, so what a new user pretrains, records, or makes as a
  gym env acts where the packaged base does.
"""

from __future__ import annotations

import math

#: what each version sets: grasp mode, physics rate (Hz), commanded pad-opening rate limit (m/s),
#: external camera (pos, xyaxes, fovy), when the assisted grasp engages ("width": the command squeezes
#: below the object's width; "closing": the command drives the pads closer than they are, i.e. something
#: blocks them) and for how many control steps before it does
_V2 = {
    "grasp": "assisted",
    "physics_hz": 60,
    "finger_speed": 0.3,
    "camera": ("0 -0.22 0.8", "1 0 0 0 0.9264 0.3765", 49),
    "engage": "width",
    "assist_close_steps": 2,
}
SUITES: dict[str, dict] = {
    "v1": {
        "grasp": "friction",
        "physics_hz": 240,
        "finger_speed": math.inf,
        "camera": ("0 -0.58 0.52", "1 0 0 0 0.68 0.73", 58),
        "engage": "width",
        "assist_close_steps": 2,
    },
    "v2": _V2,
    "v3": {**_V2, "engage": "closing", "assist_close_steps": 1},  # v2 but the engage rule: renders as v2
}
SUITE = "v1"  # the default: the packaged bases' suite (tests/test_envs.py checks they agree)
LATEST_SUITE = "v3"  # the newest version
LEGACY_SUITE = "v1"  # the suite of a checkpoint whose config names none (made before versions existed)


def check_suite(name: str) -> str:
    if name not in SUITES:
        raise ValueError(f"unknown suite {name!r}; suites: {', '.join(SUITES)}")
    return name
