"""MJCF builders for the tabletop suite: primitive geometry only (fast software rendering).

Every builder returns the XML of one ``<body>`` whose origin is the object's base centre on the
table (z = 0 at the table top) and its footprint radius for layout overlap checks. Decorative
geoms (labels, caps, nozzles) are visual only (``contype=conaffinity=0``, group 1).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

VIS = 'contype="0" conaffinity="0" group="1" mass="0"'


@dataclass(frozen=True)
class Built:
    xml: str
    footprint: float  # radius of the object's bounding circle on the table (m)
    height: float  # height of the object's top above its base (m)


def _rgba(c: tuple[float, float, float, float]) -> str:
    return " ".join(f"{v:g}" for v in c)


def _body(name: str, inner: str, movable: bool) -> str:
    joint = f'<freejoint name="{name}_joint"/>' if movable else ""
    mocap = "" if movable else ' mocap="true"'
    return f'<body name="{name}" pos="0 0 0"{mocap}>{joint}{inner}</body>'


def bottle(name: str, body_rgba, cap_rgba, radius: float = 0.021, height: float = 0.11, nozzle: bool = False) -> Built:
    """A bottle with rounded shoulders and a coloured cap (or a pointed nozzle)."""
    hb = 0.36 * height  # half height of the cylindrical body
    inner = (
        f'<geom name="{name}" type="cylinder" size="{radius} {hb}" pos="0 0 {hb}" rgba="{_rgba(body_rgba)}" density="500" class="obj"/>'
        f'<geom type="ellipsoid" size="{radius} {radius} {0.12 * height}" pos="0 0 {2 * hb}" rgba="{_rgba(body_rgba)}" density="500" class="obj"/>'
        f'<geom type="cylinder" size="{0.45 * radius} {0.05 * height}" pos="0 0 {2 * hb + 0.12 * height}" rgba="{_rgba(cap_rgba)}" {VIS}/>'
    )
    if nozzle:
        inner += f'<geom type="capsule" size="{0.2 * radius} {0.04 * height}" pos="0 0 {2 * hb + 0.2 * height}" rgba="{_rgba(cap_rgba)}" {VIS}/>'
    return Built(_body(name, inner, True), radius + 0.004, 2 * hb + 0.17 * height)


def mug(name: str, rgba=(0.92, 0.92, 0.88, 1.0), radius: float = 0.032, height: float = 0.085) -> Built:
    inner = (
        f'<geom name="{name}" type="cylinder" size="{radius} {height / 2}" pos="0 0 {height / 2}" rgba="{_rgba(rgba)}" class="obj"/>'
        f'<geom type="box" size="0.006 0.008 {0.3 * height}" pos="{radius + 0.01} 0 {height / 2}" rgba="{_rgba(rgba)}" {VIS}/>'
    )
    return Built(_body(name, inner, False), radius + 0.02, height)


def open_box(
    name: str,
    rgba,
    inner_x: float,
    inner_y: float,
    wall_h: float,
    wall_t: float = 0.008,
    label_rgba=None,
    rounded: bool = False,
) -> Built:
    """An open-topped container (crate / bin): a floor and four walls; static (mocap) body."""
    hx, hy, t = inner_x / 2, inner_y / 2, wall_t / 2
    c = _rgba(rgba)
    inner = (
        f'<geom name="{name}_floor" type="box" size="{hx + wall_t} {hy + wall_t} {t}" pos="0 0 {t}" rgba="{c}" class="fixture"/>'
        f'<geom type="box" size="{t} {hy + wall_t} {wall_h / 2}" pos="{hx + t} 0 {wall_h / 2}" rgba="{c}" class="fixture"/>'
        f'<geom type="box" size="{t} {hy + wall_t} {wall_h / 2}" pos="{-hx - t} 0 {wall_h / 2}" rgba="{c}" class="fixture"/>'
        f'<geom type="box" size="{hx} {t} {wall_h / 2}" pos="0 {hy + t} {wall_h / 2}" rgba="{c}" class="fixture"/>'
        f'<geom type="box" size="{hx} {t} {wall_h / 2}" pos="0 {-hy - t} {wall_h / 2}" rgba="{c}" class="fixture"/>'
    )
    if label_rgba is not None:  # a label on the wall facing the robot (-y)
        inner += f'<geom type="box" size="{0.45 * hx} 0.001 {0.25 * wall_h}" pos="0 {-hy - wall_t - 0.001} {0.55 * wall_h}" rgba="{_rgba(label_rgba)}" {VIS}/>'
    if rounded:  # rounded rim: capsules along the top edges
        for sx in (-1, 1):
            inner += f'<geom type="capsule" size="{t * 1.2} {hy + wall_t}" pos="{sx * (hx + t)} 0 {wall_h}" euler="90 0 0" rgba="{c}" {VIS}/>'
        for sy in (-1, 1):
            inner += f'<geom type="capsule" size="{t * 1.2} {hx + wall_t}" pos="0 {sy * (hy + t)} {wall_h}" euler="0 90 0" rgba="{c}" {VIS}/>'
    half_diag = math.hypot(hx + wall_t, hy + wall_t)
    return Built(_body(name, inner, False), half_diag, wall_h)


def package(name: str, rgba, half: tuple[float, float, float], label_colors=(), density: float = 300.0) -> Built:
    """A rectangular package (raisin box, butter) lying flat; optional multicoloured label stripes."""
    hx, hy, hz = half
    inner = f'<geom name="{name}" type="box" size="{hx} {hy} {hz}" pos="0 0 {hz}" rgba="{_rgba(rgba)}" density="{density}" class="obj"/>'
    n = len(label_colors)
    for i, col in enumerate(label_colors):  # stripes on the top face and the face towards the robot
        x = -hx + (2 * i + 1) * hx / n
        inner += f'<geom type="box" size="{0.8 * hx / n} {0.7 * hy} 0.0008" pos="{x} 0 {2 * hz + 0.0008}" rgba="{_rgba(col)}" {VIS}/>'
        inner += f'<geom type="box" size="{0.8 * hx / n} 0.0008 {0.6 * hz}" pos="{x} {-hy - 0.0008} {hz}" rgba="{_rgba(col)}" {VIS}/>'
    return Built(_body(name, inner, True), math.hypot(hx, hy) + 0.004, 2 * hz)


def bowl(
    name: str,
    rgba,
    bottom_r: float = 0.026,
    wall_len: float = 0.04,
    tilt_deg: float = 30.0,
    n_walls: int = 8,
    movable: bool = True,
    inner_rgba=None,
) -> Built:
    """A bowl: a bottom disk and a ring of outward-tilted wall plates (nests on a bowl of its shape)."""
    c = _rgba(rgba)
    ci = _rgba(inner_rgba or rgba)
    bt = 0.003
    tilt = math.radians(tilt_deg)
    rc = bottom_r + 0.5 * wall_len * math.sin(tilt)
    zc = 2 * bt + 0.5 * wall_len * math.cos(tilt)
    half_w = rc * math.tan(math.pi / n_walls) * 1.02
    cls = "obj" if movable else "fixture"
    inner = f'<geom name="{name}" type="cylinder" size="{bottom_r} {bt}" pos="0 0 {bt}" rgba="{ci}" class="{cls}"/>'
    for i in range(n_walls):
        a = 2 * math.pi * i / n_walls
        # wall plate: local x = radial (thickness), y = tangential, z = along the slant
        ca, sa = math.cos(a), math.sin(a)
        # orientation q = qz(a) * qy(tilt): tilt the plate's slant axis outwards, then yaw it to angle a
        cz, sz, cy, sy = math.cos(a / 2), math.sin(a / 2), math.cos(tilt / 2), math.sin(tilt / 2)
        quat = f"{cz * cy:.6f} {-sz * sy:.6f} {cz * sy:.6f} {cy * sz:.6f}"
        inner += (
            f'<geom type="box" size="0.003 {half_w:.5f} {wall_len / 2}" pos="{rc * ca:.5f} {rc * sa:.5f} {zc:.5f}" '
            f'quat="{quat}" rgba="{c}" class="{cls}"/>'
        )
    top_r = bottom_r + wall_len * math.sin(tilt) + 0.003
    return Built(_body(name, inner, movable), top_r + 0.004, 2 * bt + wall_len * math.cos(tilt))


def rubiks_cube(name: str, half: float = 0.026) -> Built:
    inner = f'<geom name="{name}" type="box" size="{half} {half} {half}" pos="0 0 {half}" material="rubiks" density="400" class="obj"/>'
    return Built(_body(name, inner, True), half * 1.42 + 0.004, 2 * half)


def banana(name: str, radius: float = 0.016, half_len: float = 0.035) -> Built:
    """A curved banana from two capsules meeting at an angle (grasped at the middle)."""
    y = (0.95, 0.85, 0.15, 1.0)
    ang = 18.0
    dx = half_len * math.cos(math.radians(ang))
    dy = half_len * math.sin(math.radians(ang))
    inner = (
        f'<geom name="{name}" type="capsule" size="{radius} {half_len}" pos="{-dx} {dy} {radius}" euler="0 90 {-ang}" rgba="{_rgba(y)}" density="600" class="obj"/>'
        f'<geom type="capsule" size="{radius} {half_len}" pos="{dx} {dy} {radius}" euler="0 90 {ang}" rgba="{_rgba(y)}" density="600" class="obj"/>'
    )
    return Built(_body(name, inner, True), 2 * half_len + radius, 2 * radius)


def block(name: str, rgba=(0.15, 0.3, 0.9, 1.0), half: float = 0.02) -> Built:
    inner = f'<geom name="{name}" type="box" size="{half} {half} {half}" pos="0 0 {half}" rgba="{_rgba(rgba)}" class="fixture"/>'
    return Built(_body(name, inner, False), half * 1.42 + 0.004, 2 * half)


def spoon(name: str) -> Built:
    s = "0.75 0.75 0.78 1"
    inner = (
        f'<geom name="{name}" type="capsule" size="0.005 0.05" pos="-0.02 0 0.005" euler="0 90 0" rgba="{s}" class="fixture"/>'
        f'<geom type="ellipsoid" size="0.022 0.015 0.006" pos="0.05 0 0.006" rgba="{s}" class="fixture"/>'
    )
    return Built(_body(name, inner, False), 0.08, 0.012)


def can(name: str, radius: float = 0.032, height: float = 0.09) -> Built:
    inner = (
        f'<geom name="{name}" type="cylinder" size="{radius} {height / 2}" pos="0 0 {height / 2}" rgba="0.7 0.7 0.72 1" class="fixture"/>'
        f'<geom type="cylinder" size="{radius + 0.0008} {0.28 * height}" pos="0 0 {height / 2}" rgba="0.55 0.35 0.2 1" {VIS}/>'
    )
    return Built(_body(name, inner, False), radius + 0.004, height)
