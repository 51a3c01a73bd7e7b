"""Scenes and tasks of the built-in tabletop suite, mirroring the paper's RoboLab tasks (App. A.6,
Table A4) so that the paper's prompt sets describe what the camera sees.

Frame: the robot stands at -y looking towards +y; +x is the robot's (and the image's) right;
"in front of" means nearer the robot / camera (smaller y), "behind" means further (larger y).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

from mosar.envs import assets as A

RED = (0.78, 0.08, 0.06, 1.0)
ORANGE = (1.0, 0.5, 0.05, 1.0)
DRESSING = (0.93, 0.88, 0.7, 1.0)
GREEN = (0.1, 0.65, 0.2, 1.0)
PURPLE = (0.45, 0.2, 0.6, 1.0)
WHITE = (0.96, 0.96, 0.96, 1.0)
YELLOW = (0.95, 0.8, 0.05, 1.0)
GREY = (0.5, 0.5, 0.52, 1.0)
BUTTER = (0.98, 0.93, 0.6, 1.0)
RAISIN = (0.55, 0.1, 0.15, 1.0)
LABEL = ((0.95, 0.2, 0.1, 1.0), (0.1, 0.5, 0.9, 1.0), (0.95, 0.85, 0.1, 1.0), (0.2, 0.7, 0.3, 1.0))


@dataclass(frozen=True)
class ObjectSpec:
    """One object of a scene: how to build it, where it stands by default, how the expert grasps it."""

    name: str
    build: Callable[[], A.Built]
    pos: tuple[float, float]
    yaw: float = 0.0
    movable: bool = True
    grasp_width: float = 0.0  # object width across the fingers (m)
    grasp_z: float = 0.0  # TCP height above the object's base for grasping (m)
    grasp_yaw: float = 0.0  # gripper yaw relative to the object's yaw (rad)
    interior: tuple[float, float] = (0.0, 0.0)  # half extents of a container's inside (m)
    yaw_randomised: bool = True  # containers keep their orientation; objects get the reset yaw


@dataclass(frozen=True)
class SceneSpec:
    name: str
    objects: tuple[ObjectSpec, ...]
    #: semantic relations that every layout keeps: (a, b, axis, gap) means pos_a[axis] + gap < pos_b[axis]
    relations: tuple[tuple[str, str, int, float], ...] = ()

    def object(self, name: str) -> ObjectSpec:
        for o in self.objects:
            if o.name == name:
                return o
        raise KeyError(f"scene {self.name!r} has no object {name!r}; it has {[o.name for o in self.objects]}")


@dataclass(frozen=True)
class Goal:
    """What success means. ``kind``: in_container | in_bowl | on_bowl | behind."""

    kind: str
    target: str


@dataclass(frozen=True)
class TaskSpec:
    name: str
    scene: str
    pick: tuple[str, ...]  # objects whose placement at the goal counts (the expert takes the first)
    goal: Goal
    instructions: dict[str, str] = field(default_factory=dict)  # vague / default / specific (Table A4)
    split: str = "train"  # train | ood | mirror


def _bottle_obj(name, pos, body, cap, nozzle=False):
    return ObjectSpec(name, lambda: A.bottle(name, body, cap, nozzle=nozzle), pos, grasp_width=0.042, grasp_z=0.06)


SCENES: dict[str, SceneSpec] = {
    "sauce": SceneSpec(
        "sauce",
        (
            _bottle_obj("salad_dressing", (-0.19, 0.07), DRESSING, GREEN),
            _bottle_obj("bbq_sauce", (-0.05, 0.09), RED, ORANGE),
            ObjectSpec("mug", lambda: A.mug("mug"), (-0.06, -0.07), movable=False),
            ObjectSpec(
                "crate",
                lambda: A.open_box("crate", PURPLE, 0.17, 0.15, 0.065, label_rgba=WHITE),
                (0.17, 0.04),
                movable=False,
                interior=(0.085, 0.075),
                yaw_randomised=False,
            ),
        ),
        relations=(
            ("salad_dressing", "bbq_sauce", 0, 0.02),
            ("bbq_sauce", "crate", 0, 0.05),
            ("mug", "bbq_sauce", 1, 0.03),
        ),
    ),
    "mustard": SceneSpec(
        "mustard",
        (
            ObjectSpec(
                "left_bin",
                lambda: A.open_box("left_bin", GREY, 0.14, 0.14, 0.05, rounded=True),
                (-0.21, 0.03),
                movable=False,
                interior=(0.07, 0.07),
                yaw_randomised=False,
            ),
            _bottle_obj("mustard", (0.0, 0.06), YELLOW, YELLOW, nozzle=True),
            ObjectSpec(
                "right_bin",
                lambda: A.open_box("right_bin", GREY, 0.14, 0.14, 0.05, rounded=True),
                (0.21, 0.03),
                movable=False,
                interior=(0.07, 0.07),
                yaw_randomised=False,
            ),
        ),
        relations=(("left_bin", "mustard", 0, 0.05), ("mustard", "right_bin", 0, 0.05)),
    ),
    "raisin": SceneSpec(
        "raisin",
        (
            ObjectSpec(
                "bin",
                lambda: A.open_box("bin", GREY, 0.17, 0.14, 0.05, rounded=True),
                (0.0, -0.09),
                movable=False,
                interior=(0.085, 0.07),
                yaw_randomised=False,
            ),
            ObjectSpec(
                "butter",
                lambda: A.package("butter", BUTTER, (0.026, 0.017, 0.0125), ((0.95, 0.95, 0.95, 1.0),)),
                (-0.09, 0.12),
                grasp_width=0.034,
                grasp_z=0.014,
                grasp_yaw=1.5707963,
            ),
            ObjectSpec(
                "raisin_box",
                lambda: A.package("raisin_box", RAISIN, (0.042, 0.028, 0.022), LABEL),
                (0.09, 0.12),
                grasp_width=0.056,
                grasp_z=0.024,
                grasp_yaw=1.5707963,
            ),
        ),
        relations=(("butter", "raisin_box", 0, 0.03), ("bin", "butter", 1, 0.05), ("bin", "raisin_box", 1, 0.05)),
    ),
    "bowls": SceneSpec(
        "bowls",
        (
            ObjectSpec("left_bowl", lambda: A.bowl("left_bowl", RED), (-0.13, 0.04), grasp_width=0.066, grasp_z=0.02),
            ObjectSpec("right_bowl", lambda: A.bowl("right_bowl", RED), (0.13, 0.04), grasp_width=0.066, grasp_z=0.02),
        ),
        relations=(("left_bowl", "right_bowl", 0, 0.12),),
    ),
    "cube": SceneSpec(
        "cube",
        (
            ObjectSpec(
                "rubiks_cube", lambda: A.rubiks_cube("rubiks_cube"), (-0.17, 0.0), grasp_width=0.052, grasp_z=0.03
            ),
            ObjectSpec(
                "bowl",
                lambda: A.bowl(
                    "bowl", (0.85, 0.85, 0.9, 1.0), bottom_r=0.05, wall_len=0.045, movable=False, n_walls=10
                ),
                (0.0, 0.0),
                movable=False,
                interior=(0.06, 0.06),
            ),
            ObjectSpec(
                "banana", lambda: A.banana("banana"), (0.17, 0.0), grasp_width=0.032, grasp_z=0.017, grasp_yaw=1.5707963
            ),
        ),
        relations=(("rubiks_cube", "bowl", 0, 0.05), ("bowl", "banana", 0, 0.05)),
    ),
}

#: the three visual distractors (App. A.6), static, placed in free space away from targets and paths
DISTRACTORS: tuple[ObjectSpec, ...] = (
    ObjectSpec("blue_block", lambda: A.block("blue_block"), (0.0, 0.0), movable=False),
    ObjectSpec("spoon", lambda: A.spoon("spoon"), (0.0, 0.0), movable=False),
    ObjectSpec("mushroom_can", lambda: A.can("mushroom_can"), (0.0, 0.0), movable=False),
)

TRAINING_SCENES = ("sauce", "mustard", "raisin", "bowls")


def _i(vague: str, default: str, specific: str) -> dict[str, str]:
    return {"vague": vague, "default": default, "specific": specific}


TASKS: dict[str, TaskSpec] = {
    t.name: t
    for t in (
        TaskSpec(
            "SauceBottlesCrate",
            "sauce",
            ("bbq_sauce",),
            Goal("in_container", "crate"),
            _i(
                "Put the red bottle away",
                "Put the red bbq sauce bottle in the crate",
                "Pick up the red BBQ sauce bottle and place it inside the wooden crate",
            ),
        ),
        TaskSpec(
            "MustardInRightBin",
            "mustard",
            ("mustard",),
            Goal("in_container", "right_bin"),
            _i(
                "Use the right bin for mustard",
                "Put the mustard in the right bin",
                "Pick up the mustard bottle and place it in the bin on the right side",
            ),
        ),
        TaskSpec(
            "LargerObjectRaisinBoxInBin",
            "raisin",
            ("raisin_box",),
            Goal("in_container", "bin"),
            _i(
                "Put the larger object away",
                "Place the larger object in the grey bin.",
                "Compare the objects and put the larger raisin box in the grey bin",
            ),
        ),
        TaskSpec(
            "BowlStackingLeftOnRight",
            "bowls",
            ("left_bowl",),
            Goal("on_bowl", "right_bowl"),
            _i(
                "Stack the left bowl on the right",
                "Stack the left bowl on the right bowl",
                "Pick up the bowl to the left of the robot and place it on top of the bowl to the right of the robot",
            ),
        ),
        TaskSpec(
            "SaladDressingCrate",
            "sauce",
            ("salad_dressing",),
            Goal("in_container", "crate"),
            _i(
                "Put the salad dressing away",
                "Put the salad dressing bottle in the crate",
                "Pick up the salad dressing bottle and place it inside the wooden crate",
            ),
            split="mirror",
        ),
        TaskSpec(
            "MustardInLeftBin",
            "mustard",
            ("mustard",),
            Goal("in_container", "left_bin"),
            _i(
                "Use the left bin for mustard",
                "Put the mustard in the left bin",
                "Pick up the mustard bottle and place it in the bin on the left side",
            ),
            split="mirror",
        ),
        TaskSpec(
            "SmallerObjectButterInBin",
            "raisin",
            ("butter",),
            Goal("in_container", "bin"),
            _i(
                "Put the smaller object away",
                "Place the smaller object in the grey bin.",
                "Compare the objects and put the smaller butter in the grey bin",
            ),
            split="mirror",
        ),
        TaskSpec(
            "BowlStackingRightOnLeft",
            "bowls",
            ("right_bowl",),
            Goal("on_bowl", "left_bowl"),
            _i(
                "Stack the right bowl on the left",
                "Stack the right bowl on the left bowl",
                "Pick up the bowl to the right of the robot and place it on top of the bowl to the left of the robot",
            ),
            split="ood",
        ),
        TaskSpec(
            "RubiksCubeOrBanana",
            "cube",
            ("rubiks_cube", "banana"),
            Goal("in_bowl", "bowl"),
            _i(
                "Choose an object and put it in the bowl",
                "Put the cube or the banana in the bowl",
                "Choose either the rubiks cube or the yellow banana and place it inside the bowl",
            ),
            split="ood",
        ),
        TaskSpec(
            "RubiksCubeBehindBowl",
            "cube",
            ("rubiks_cube",),
            Goal("behind", "bowl"),
            _i(
                "Put the cube behind the bowl",
                "Put the rubiks cube behind the bowl",
                "Pick up the rubiks cube and place it on the table directly behind the bowl, further from you",
            ),
            split="ood",
        ),
    )
}

TRAINING_TASKS = ("SauceBottlesCrate", "MustardInRightBin", "LargerObjectRaisinBoxInBin", "BowlStackingLeftOnRight")
OOD_TASKS = ("RubiksCubeOrBanana", "RubiksCubeBehindBowl", "BowlStackingRightOnLeft")
GOAL_SWAP = {
    "SauceBottlesCrate": "SaladDressingCrate",
    "MustardInRightBin": "MustardInLeftBin",
    "LargerObjectRaisinBoxInBin": "SmallerObjectButterInBin",
    "BowlStackingLeftOnRight": "BowlStackingRightOnLeft",
}


def get_task(name: str) -> TaskSpec:
    """The task called ``name``; an unknown name raises a ValueError listing the known ones."""
    try:
        return TASKS[name]
    except KeyError:
        raise ValueError(f"unknown task {name!r}; known tasks: {', '.join(TASKS)}") from None
