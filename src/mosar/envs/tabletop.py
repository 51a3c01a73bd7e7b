"""The built-in MuJoCo tabletop suite: one env per task instance, gymnasium-style.

Robot: a free-floating parallel-jaw gripper (Cartesian x, y, z and yaw on position-controlled slide /
hinge joints, two position-controlled fingers with bounded force).

Suite versions (``EnvConfig.suite``; every evaluation file records the one it ran on):

- ``v3`` (the newest, ``mosar.suites.LATEST_SUITE``): v2 with OmniGibson's engage rule — the weld engages once the command drives the
  pads closer than they are (the gripper closes on something that blocks it) for ``assist_close_steps``
  (1) control step while both pads touch the object, instead of v2's "the command has squeezed below
  the object's width" (by then a bowl pinched off-centre had been squeezed out). Rendered as v2.
- ``v2``: *assisted grasp* as OmniGibson's assisted mode — when the gripper command has
  squeezed below the object's width for ``assist_close_steps`` control steps and both finger pads touch
  a movable object, a weld equality constraint (declared inactive per object) attaches it to the hand at
  its current relative pose; the weld is released as soon as the command opens 1 cm past the held pads
  (``RELEASE_MARGIN``).
  Physics at 60 Hz (the paper's rate), and an external camera that frames the workspace (objects span
  several pixels at 64 x 64).
- ``v1`` (the default, ``mosar.suites.SUITE``): friction grasps only (nothing welded), physics at 240 Hz (MuJoCo's
  friction grasps of small objects need finer steps), the original wide external camera; the suite of every
  packaged base (v4, v9a) and every study. A checkpoint records its suite and is evaluated on it.

Action: one control step is a normalised end-effector target ``a in [-1, 1]^5`` =
(x, y, z, yaw, gripper); the gripper value maps linearly from -1 (fully open, 11 cm) to +1 (closed).
A chunk ``(H, 5)`` is H consecutive targets. The env limits the target's speed (``max_speed``,
``max_yaw_rate``) and interpolates it over the physics substeps. Control runs at ``control_hz``
(15 Hz as the paper).

Observation: ``{"external": uint8 (S, S, 3), "wrist": uint8 (S, S, 3), "state": float32 (6,),
"instruction": str}``; ``state`` = TCP xyz (normalised like the action), sin/cos of yaw, finger
opening in [0, 1].
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mosar.envs.render import configure_gl, make_renderer
from mosar.suites import SUITE, SUITES, check_suite

configure_gl()

import mujoco  # noqa: E402

from mosar.envs.outcomes import OutcomeTracker  # noqa: E402
from mosar.envs.scenes import DISTRACTORS, SCENES, ObjectSpec, SceneSpec, TaskSpec, get_task  # noqa: E402
from mosar.envs.success import goal_success, task_success  # noqa: E402

ACTION_DIM = 5
STATE_DIM = 6
#: workspace of the TCP target: x, y, z (m) and yaw (rad)
WORKSPACE_LOW = np.array([-0.36, -0.26, 0.0, -math.pi / 2], dtype=np.float64)
WORKSPACE_HIGH = np.array([0.36, 0.28, 0.32, math.pi / 2], dtype=np.float64)
FINGER_MAX = 0.055  # max finger travel each side (m): 11 cm opening
HAND_HOME = np.array([0.0, -0.12, 0.22, 0.0])
TABLE_X, TABLE_Y = 0.45, 0.35
GRASP_MODES = ("assisted", "friction")
RELEASE_MARGIN = 0.01  # assisted grasp: the weld lets go when the command opens 1 cm past the held pads
CLOSING_MARGIN = 0.002  # assisted grasp, "closing" rule: the command is at least 2 mm closer than the pads
ENGAGE_RULES = ("width", "closing")


@dataclass(frozen=True)
class EnvConfig:
    """Settings of one tabletop env (any field overridable)."""

    image_size: int = 64  # square camera images (pixels)
    cameras: tuple[str, ...] = ("external", "wrist")
    suite: str = SUITE  # suite version (SUITES): sets the grasp mode, physics rate and camera below
    grasp: str = ""  # assisted | friction ("": the suite's)
    control_hz: int = 15  # policy / control rate (paper: 15 Hz)
    physics_hz: int = 0  # physics rate, a multiple of control_hz (0: the suite's)
    assist_close_steps: int = (
        0  # assisted grasp: control steps of closing command before the weld engages (0: the suite's)
    )
    engage: str = ""  # assisted grasp: what counts as closing, "width" | "closing" ("": the suite's; mosar.suites)
    finger_speed: float = (
        0.0  # limit on the commanded pad opening's rate (m/s; 0: the suite's; v2 0.3: no tunnelling at 60 Hz)
    )
    time_limit: int = 150  # control steps per episode (paper: 450; CPU default 10 s)
    layout_displacement: float = 0.07  # per env index, each object up to 7 cm from the default (App. A.1)
    reset_displacement: float = 0.07  # each reset adds up to 7 cm ...
    reset_yaw: float = 0.5  # ... and a yaw up to 0.5 rad (App. A.1)
    max_speed: float = 0.45  # TCP target speed limit (m/s)
    max_yaw_rate: float = 3.0  # yaw target speed limit (rad/s)
    settle_steps: int = 30  # physics steps to let objects settle after a reset

    def __post_init__(self) -> None:
        check_suite(self.suite)
        if not self.grasp:
            object.__setattr__(self, "grasp", SUITES[self.suite]["grasp"])
        for name in ("physics_hz", "finger_speed", "assist_close_steps"):
            if not getattr(self, name):
                object.__setattr__(self, name, SUITES[self.suite][name])
        if not self.engage:
            object.__setattr__(self, "engage", SUITES[self.suite]["engage"])
        if self.engage not in ENGAGE_RULES:
            raise ValueError(f"unknown assisted-grasp rule {self.engage!r}; rules: {', '.join(ENGAGE_RULES)}")
        if self.grasp not in GRASP_MODES:
            raise ValueError(f"unknown grasp mode {self.grasp!r}; modes: {', '.join(GRASP_MODES)}")
        if self.assist_close_steps < 1:
            raise ValueError(f"assist_close_steps must be >= 1, got {self.assist_close_steps}")
        if self.image_size < 8:
            raise ValueError(f"image_size must be >= 8, got {self.image_size}")
        if self.physics_hz % self.control_hz:
            raise ValueError(f"physics_hz {self.physics_hz} must be a multiple of control_hz {self.control_hz}")
        if self.time_limit < 1:
            raise ValueError(f"time_limit must be >= 1, got {self.time_limit}")
        for cam in self.cameras:
            if cam not in ("external", "wrist"):
                raise ValueError(f"unknown camera {cam!r}; cameras are 'external' and 'wrist'")

    @property
    def substeps(self) -> int:
        return self.physics_hz // self.control_hz


def env_config_for(policy, **overrides) -> EnvConfig:
    """The env settings a policy acts in: its camera size and the suite version it was trained on (or
    ``suite=``, when given and not empty, and only a suite its camera renders alike: a v2 policy on v3)."""
    own = getattr(policy.cfg, "suite", SUITE)
    suite = check_suite(overrides.pop("suite", "") or own)
    alike = [k for k, v in SUITES.items() if v["camera"] == SUITES[own]["camera"]]
    if suite not in alike:
        raise ValueError(
            f"a suite-{own} policy cannot act in suite {suite}: its external camera differs "
            f"(suites that render alike: {', '.join(alike)})"
        )
    return EnvConfig(image_size=policy.cfg.image_size, suite=suite, **overrides)


# ----------------------------------------------------------------------------------- normalisation
def normalize_target(target: np.ndarray) -> np.ndarray:
    """Physical (x, y, z, yaw, grip) -> normalised action in [-1, 1]^5."""
    out = np.empty(ACTION_DIM, dtype=np.float64)
    out[:4] = 2.0 * (target[:4] - WORKSPACE_LOW) / (WORKSPACE_HIGH - WORKSPACE_LOW) - 1.0
    out[4] = target[4]
    return out


def denormalize_action(action: np.ndarray) -> np.ndarray:
    """Normalised action -> physical (x, y, z, yaw, grip), clipped to the workspace."""
    a = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
    out = np.empty(ACTION_DIM, dtype=np.float64)
    out[:4] = WORKSPACE_LOW + (a[:4] + 1.0) * 0.5 * (WORKSPACE_HIGH - WORKSPACE_LOW)
    out[4] = a[4]
    return out


def grip_for_opening(width: float) -> float:
    """Gripper command whose finger target opening is ``width`` (m)."""
    return float(np.clip(1.0 - width / FINGER_MAX, -1.0, 1.0))


def yaw_quat(yaw: float) -> np.ndarray:
    return np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])


def quat_yaw(q: np.ndarray) -> float:
    w, x, y, z = q
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def wrap_half_pi(angle: float) -> float:
    """Wrap to [-pi/2, pi/2): a parallel gripper is symmetric under a half turn."""
    return (angle + math.pi / 2) % math.pi - math.pi / 2


# ---------------------------------------------------------------------------------------- model
def build_xml(scene: SceneSpec, distractors: bool, config: EnvConfig) -> str:
    """The MJCF of a scene (with or without the three visual distractors)."""
    bodies = "".join(o.build().xml for o in scene.objects)
    if distractors:
        bodies += "".join(o.build().xml for o in DISTRACTORS)
    s = config.image_size
    cam_pos, cam_axes, cam_fovy = SUITES[config.suite]["camera"]
    welds = ""
    if config.grasp == "assisted":  # one inactive weld per movable object, engaged by TabletopEnv._assist
        welds = "".join(
            f'<weld name="grasp_{o.name}" body1="hand" body2="{o.name}" active="false"/>'
            for o in scene.objects
            if o.movable
        )
    return f"""
<mujoco model="mosar_{scene.name}">
  <compiler angle="degree" autolimits="true"/>
  <option timestep="{1.0 / config.physics_hz:.8f}" integrator="implicitfast" cone="elliptic" impratio="5"/>
  <size memory="8M"/>
  <visual>
    <quality shadowsize="0" offsamples="0"/>
    <global offwidth="{max(s, 320)}" offheight="{max(s, 320)}" fovy="50"/>
    <headlight ambient="0.45 0.45 0.45" diffuse="0.5 0.5 0.5" specular="0 0 0"/>
  </visual>
  <asset>
    <texture name="rubiks" type="cube" builtin="checker" rgb1="0.9 0.1 0.1" rgb2="0.1 0.3 0.9" mark="edge" markrgb="0.05 0.05 0.05" width="60" height="60"/>
    <material name="rubiks" texture="rubiks" texrepeat="1 1"/>
    <texture name="wood" type="2d" builtin="flat" rgb1="0.62 0.48 0.33" width="8" height="8"/>
    <material name="table" texture="wood"/>
  </asset>
  <default>
    <default class="obj"><geom condim="4" friction="1.0 0.02 0.001" solref="0.01 1"/></default>
    <default class="fixture"><geom condim="3" friction="0.8 0.02 0.001"/></default>
    <default class="finger"><geom condim="4" friction="1.6 0.03 0.001" solref="0.01 1" rgba="0.25 0.25 0.28 1"/></default>
  </default>
  <worldbody>
    <light pos="0 -0.2 1.4" dir="0 0.15 -1" diffuse="0.45 0.45 0.45" castshadow="false"/>
    <geom name="floor" type="plane" pos="0 0 -0.75" size="3 3 0.1" rgba="0.3 0.3 0.32 1"/>
    <geom name="table" type="box" size="{TABLE_X} {TABLE_Y} 0.02" pos="0 0 -0.02" material="table" friction="0.8 0.02 0.001"/>
    <camera name="external" pos="{cam_pos}" xyaxes="{cam_axes}" fovy="{cam_fovy}"/>
    <body name="hand" pos="0 0 0.06" gravcomp="1">
      <joint name="hand_x" type="slide" axis="1 0 0" damping="70" range="-0.4 0.4"/>
      <joint name="hand_y" type="slide" axis="0 1 0" damping="70" range="-0.3 0.32"/>
      <joint name="hand_z" type="slide" axis="0 0 1" damping="70" range="-0.02 0.36"/>
      <joint name="hand_yaw" type="hinge" axis="0 0 1" damping="1.5" armature="0.01" range="-120 120"/>
      <inertial pos="0 0 0" mass="0.35" diaginertia="0.001 0.001 0.001"/>
      <geom name="palm" type="box" size="0.016 0.032 0.01" rgba="0.2 0.2 0.22 1" contype="1" conaffinity="1"/>
      <geom type="cylinder" size="0.012 0.04" pos="0 0 0.05" rgba="0.85 0.85 0.87 1" contype="0" conaffinity="0" group="1"/>
      <camera name="wrist" pos="0 -0.05 -0.02" xyaxes="1 0 0 0 0.89 0.45" fovy="80"/>
      <site name="tcp" pos="0 0 -0.06" size="0.004" rgba="1 0 0 0" group="3"/>
      <body name="finger_l" pos="-0.006 0 -0.04" gravcomp="1">
        <joint name="finger_l" type="slide" axis="-1 0 0" range="0 {FINGER_MAX}" damping="6" armature="0.005"/>
        <geom name="finger_l" type="box" size="0.006 0.012 0.03" mass="0.04" class="finger"/>
      </body>
      <body name="finger_r" pos="0.006 0 -0.04" gravcomp="1">
        <joint name="finger_r" type="slide" axis="1 0 0" range="0 {FINGER_MAX}" damping="6" armature="0.005"/>
        <geom name="finger_r" type="box" size="0.006 0.012 0.03" mass="0.04" class="finger"/>
      </body>
    </body>
    {bodies}
  </worldbody>
  <actuator>
    <position name="act_x" joint="hand_x" kp="3000" ctrlrange="-0.4 0.4"/>
    <position name="act_y" joint="hand_y" kp="3000" ctrlrange="-0.3 0.32"/>
    <position name="act_z" joint="hand_z" kp="3000" ctrlrange="-0.02 0.36"/>
    <position name="act_yaw" joint="hand_yaw" kp="30" ctrlrange="-2.1 2.1"/>
    <position name="act_fl" joint="finger_l" kp="500" forcerange="-25 25" ctrlrange="0 {FINGER_MAX}"/>
    <position name="act_fr" joint="finger_r" kp="500" forcerange="-25 25" ctrlrange="0 {FINGER_MAX}"/>
  </actuator>
  <equality>{welds}</equality>
</mujoco>
"""


# --------------------------------------------------------------------------------------- layouts
Pose = tuple[float, float, float]  # x, y, yaw


def _valid(scene: SceneSpec, poses: dict[str, Pose], fp: dict[str, float]) -> bool:
    names = list(poses)
    for i, a in enumerate(names):
        x, y, _ = poses[a]
        if abs(x) > 0.34 - 0.5 * fp[a] or not -0.21 < y < 0.25 or abs(x) + fp[a] > TABLE_X or abs(y) + fp[a] > TABLE_Y:
            return False
        for b in names[i + 1 :]:
            if math.hypot(x - poses[b][0], y - poses[b][1]) < fp[a] + fp[b] + 0.012:
                return False
    for a, b, axis, gap in scene.relations:
        if not poses[a][axis] + gap < poses[b][axis]:
            return False
    return True


def _perturb(
    scene: SceneSpec, base: dict[str, Pose], rng: np.random.Generator, radius: float, yaw: float, fp: dict[str, float]
) -> dict[str, Pose]:
    """Displace every object uniformly within ``radius`` (disk) and yaw it within ``yaw``,
    rejecting overlaps and broken relations; the radius shrinks if no valid draw is found."""
    r = radius
    for attempt in range(2000):
        if attempt and attempt % 200 == 0:
            r *= 0.8
        out = {}
        for o in scene.objects:
            bx, by, byaw = base[o.name]
            rho, phi = r * math.sqrt(rng.random()), 2 * math.pi * rng.random()
            dyaw = rng.uniform(-yaw, yaw) if o.yaw_randomised else 0.0
            out[o.name] = (bx + rho * math.cos(phi), by + rho * math.sin(phi), byaw + dyaw)
        if _valid(scene, out, fp):
            return out
    return dict(base)


def layout_for_env(scene: SceneSpec, seed: int, env_index: int, config: EnvConfig) -> dict[str, Pose]:
    """The env index's own layout (App. A.1): each object up to ``layout_displacement`` from the
    task default; a function of (seed, scene, env index) only, the same for every method."""
    fp = {o.name: o.build().footprint for o in scene.objects}
    rng = np.random.default_rng([seed, env_index, _stable_hash(scene.name), 0])
    default = {o.name: (o.pos[0], o.pos[1], o.yaw) for o in scene.objects}
    return _perturb(scene, default, rng, config.layout_displacement, 0.0, fp)


def _stable_hash(text: str) -> int:
    return int.from_bytes(text.encode()[:8].ljust(8, b"\0"), "little") % (2**31)


# ------------------------------------------------------------------------------------------- env
class TabletopEnv:
    """One task instance of the tabletop suite (gymnasium-style ``reset`` / ``step``).

    Determinism: the layout depends on ``(seed, env_index)``; the k-th reset draws its extra
    displacement and yaw from ``(seed, env_index, k)``. The same seed gives the same layouts,
    episodes and (for a deterministic policy) trajectories.
    """

    def __init__(
        self,
        task: str,
        config: EnvConfig | None = None,
        seed: int = 0,
        env_index: int = 0,
        distractors: bool = False,
        render: bool = True,
        instruction: str | None = None,
        also_score: tuple[str, ...] = (),
    ) -> None:
        self.task: TaskSpec = get_task(task)
        self.also_score = tuple(get_task(t).name for t in also_score)
        for t in self.also_score:
            if get_task(t).scene != self.task.scene:
                raise ValueError(f"extra scorer {t!r} belongs to another scene than {task!r}")
        self.also_result: dict[str, bool] = {}
        self.outcome = ""  # why the episode ended (mosar.envs.outcomes), set at its end
        self.config = config or EnvConfig()
        self.scene: SceneSpec = SCENES[self.task.scene]
        self.seed, self.env_index, self.distractors = int(seed), int(env_index), bool(distractors)
        self.instruction = instruction or self.task.instructions["default"]
        self.model = mujoco.MjModel.from_xml_string(build_xml(self.scene, self.distractors, self.config))
        self.data = mujoco.MjData(self.model)
        self._render = render
        self._renderer = None
        self._ids()
        self._outcomes = OutcomeTracker(self.task, [o.name for o in self.scene.objects])
        self.layout = layout_for_env(self.scene, self.seed, self.env_index, self.config)
        self.reset_count = 0
        self.steps = 0
        self.succeeded = False
        self._target = np.zeros(ACTION_DIM)

    # ---- ids and state access
    def _ids(self) -> None:
        m = self.model
        name2id = lambda kind, n: mujoco.mj_name2id(m, kind, n)
        self._tcp = name2id(mujoco.mjtObj.mjOBJ_SITE, "tcp")
        self._finger_geoms = {
            name2id(mujoco.mjtObj.mjOBJ_GEOM, "finger_l"),
            name2id(mujoco.mjtObj.mjOBJ_GEOM, "finger_r"),
        }
        self._table = name2id(mujoco.mjtObj.mjOBJ_GEOM, "table")
        self._hand_qadr = [
            m.jnt_qposadr[name2id(mujoco.mjtObj.mjOBJ_JOINT, j)]
            for j in ("hand_x", "hand_y", "hand_z", "hand_yaw", "finger_l", "finger_r")
        ]
        self._body = {}
        specs = list(self.scene.objects) + (list(DISTRACTORS) if self.distractors else [])
        self._specs = {o.name: o for o in specs}
        self._built = {o.name: o.build() for o in specs}
        for o in specs:
            self._body[o.name] = name2id(mujoco.mjtObj.mjOBJ_BODY, o.name)
        self._mocap = {n: m.body_mocapid[b] for n, b in self._body.items() if m.body_mocapid[b] >= 0}
        self._pad = {name2id(mujoco.mjtObj.mjOBJ_GEOM, "finger_l"): 0, name2id(mujoco.mjtObj.mjOBJ_GEOM, "finger_r"): 1}
        self._hand = name2id(mujoco.mjtObj.mjOBJ_BODY, "hand")
        self._weld = {
            o.name: name2id(mujoco.mjtObj.mjOBJ_EQUALITY, f"grasp_{o.name}")
            for o in self.scene.objects
            if self.config.grasp == "assisted" and o.movable
        }
        self._squeeze = dict.fromkeys(
            self._weld, 0
        )  # consecutive control steps squeezing each object (the suite's rule)
        self.attached: str | None = None  # the object the assisted grasp holds
        self._hold = 0.0  # pad opening when the weld engaged: the fingers close no further while it holds
        self._qadr = {}
        for n, b in self._body.items():
            if m.body_mocapid[b] < 0:
                self._qadr[n] = m.jnt_qposadr[m.body_jntadr[b]]

    def object_position(self, name: str) -> np.ndarray:
        """World position of the object's base origin."""
        return self.data.xpos[self._body[name]].copy()

    def object_com(self, name: str) -> np.ndarray:
        return self.data.xipos[self._body[name]].copy()

    def object_yaw(self, name: str) -> float:
        return quat_yaw(self.data.xquat[self._body[name]])

    def object_height(self, name: str) -> float:
        return self._built[name].height

    def object_footprint(self, name: str) -> float:
        return self._built[name].footprint

    def spec(self, name: str) -> ObjectSpec:
        return self._specs[name]

    def tcp_position(self) -> np.ndarray:
        return self.data.site_xpos[self._tcp].copy()

    def hand_yaw(self) -> float:
        return float(self.data.qpos[self._hand_qadr[3]])

    def finger_opening(self) -> float:
        """Distance between the finger pads (m)."""
        return float(self.data.qpos[self._hand_qadr[4]] + self.data.qpos[self._hand_qadr[5]])

    def contacts(self, name: str) -> tuple[bool, bool, set[int]]:
        """(touches a finger, touches the table, ids of other bodies touched) for object ``name``. An
        object the assisted grasp holds counts as touching a finger (it is not released)."""
        b = self._body[name]
        finger, table = self.attached == name, False
        others: set[int] = set()
        gb = self.model.geom_bodyid
        for c in self.data.contact[: self.data.ncon]:
            g1, g2 = c.geom1, c.geom2
            if gb[g1] == b:
                other = g2
            elif gb[g2] == b:
                other = g1
            else:
                continue
            if other in self._finger_geoms:
                finger = True
            elif other == self._table:
                table = True
            else:
                others.add(int(gb[other]))
        return finger, table, others

    def body_id(self, name: str) -> int:
        return self._body[name]

    def copy_state_from(self, other: "TabletopEnv") -> None:
        """Make this env (same task, suite and layout seed) a copy of ``other``'s current state: the
        simulator (``mj_copyData``) and the env's own state (held object, command, step count), so that
        an expert can be run forward here without touching ``other`` (DAgger's labels)."""
        if (other.task.name, other.config, other.distractors) != (self.task.name, self.config, self.distractors):
            raise ValueError("copy_state_from needs an env of the same task, config and distractors")
        mujoco.mj_copyData(self.data, other.model, other.data)
        self.model.eq_data[:] = other.model.eq_data  # the engaged weld's relative pose
        self.attached, self._hold, self._squeeze = other.attached, other._hold, dict(other._squeeze)
        self._target = other._target.copy()
        self.steps, self.succeeded, self.instruction = other.steps, other.succeeded, other.instruction

    # ---- assisted grasp (suites v2 and v3)
    def _pad_contacts(self) -> dict[int, list[bool]]:
        """Body id -> [left pad touches it, right pad touches it], from one pass over the contacts."""
        gb, out = self.model.geom_bodyid, {}
        for c in self.data.contact[: self.data.ncon]:
            for pad, other in ((c.geom1, c.geom2), (c.geom2, c.geom1)):
                if pad in self._pad:
                    out.setdefault(int(gb[other]), [False, False])[self._pad[pad]] = True
        return out

    def pads_touching(self, name: str) -> tuple[bool, bool]:
        """Whether the (left, right) finger pad touches object ``name``."""
        left, right = self._pad_contacts().get(self._body[name], (False, False))
        return left, right

    def _between_pads(self) -> set[str]:
        """The weldable objects both finger pads touch."""
        touched = self._pad_contacts()
        return {name for name in self._weld if all(touched.get(self._body[name], (False, False)))}

    def _attach(self, name: str) -> None:
        """Engage ``name``'s weld at the object's current pose relative to the hand (written into the
        weld's ``eq_data`` first: else MuJoCo pulls the object to its compile-time relative pose)."""
        d, eq = self.data, self._weld[name]
        ph, qh = d.xpos[self._hand], d.xquat[self._hand]
        po, qo = d.xpos[self._body[name]], d.xquat[self._body[name]]
        qinv, rel, rq = np.zeros(4), np.zeros(3), np.zeros(4)
        mujoco.mju_negQuat(qinv, qh)
        mujoco.mju_rotVecQuat(rel, po - ph, qinv)
        mujoco.mju_mulQuat(rq, qinv, qo)
        self.model.eq_data[eq, 3:6] = rel
        self.model.eq_data[eq, 6:10] = rq
        d.eq_active[eq] = 1
        self.attached = name
        self._hold = self.finger_opening()

    def _release(self) -> None:
        if self.attached is not None:
            self.data.eq_active[self._weld[self.attached]] = 0
            self.attached = None

    def _assist(self, grip: float) -> None:
        """After a control step whose gripper command is ``grip``: count the steps each object has been
        squeezed (v2's rule: the command below its width; v3's: the command at least ``CLOSING_MARGIN``
        closer than the pads are, both pads on the object), and engage the weld of one squeezed for
        ``assist_close_steps`` steps that both pads touch. (The release happens in ``step``, before the
        fingers move.)"""
        if not self._weld:
            return
        opening = FINGER_MAX * (1.0 - grip)  # commanded distance between the pads (m)
        both = None  # the objects both pads touch: one pass over the contacts, only when needed
        if self.config.engage == "closing":  # the command drives the pads closer than they are, onto the object
            both = self._between_pads() if opening < self.finger_opening() - CLOSING_MARGIN else set()
            squeezing = {name: name in both for name in self._weld}
        else:
            squeezing = {name: opening < self._specs[name].grasp_width for name in self._weld}
        for name, now in squeezing.items():
            self._squeeze[name] = self._squeeze[name] + 1 if now else 0
        if self.attached is not None:
            return
        ready = [name for name, n in self._squeeze.items() if n >= self.config.assist_close_steps]
        if ready:
            both = self._between_pads() if both is None else both
            for name in ready:
                if name in both:
                    self._attach(name)
                    return

    # ---- reset / step
    def reset(self, instruction: str | None = None, episode: int | None = None) -> dict:
        """Start an episode: the env index's layout plus this reset's displacement and yaw.
        ``episode`` sets which reset of this env index it is (default: the next one), so a resumed
        run recreates the same episodes."""
        if episode is not None:
            if episode < 0:
                raise ValueError(f"episode must be >= 0, got {episode}")
            self.reset_count = int(episode)
        if instruction is not None:
            if not isinstance(instruction, str) or not instruction.strip():
                raise ValueError(f"instruction must be a non-empty string, got {instruction!r}")
            self.instruction = instruction
        cfg = self.config
        fp = {o.name: self._built[o.name].footprint for o in self.scene.objects}
        rng = np.random.default_rng([self.seed, self.env_index, _stable_hash(self.scene.name), 1, self.reset_count])
        poses = _perturb(self.scene, self.layout, rng, cfg.reset_displacement, cfg.reset_yaw, fp)
        self.reset_count += 1
        mujoco.mj_resetData(self.model, self.data)  # also deactivates every weld
        self.attached = None
        self._squeeze = dict.fromkeys(self._weld, 0)
        for name, (x, y, yaw) in poses.items():
            self._place(name, x, y, yaw)
        if self.distractors:
            for name, (x, y, yaw) in self._distractor_poses(poses, rng).items():
                self._place(name, x, y, yaw)
        hand = HAND_HOME
        q = self.data.qpos
        for i, v in enumerate(hand):
            q[self._hand_qadr[i]] = v
        q[self._hand_qadr[4]] = q[self._hand_qadr[5]] = FINGER_MAX
        self._target = np.array([*hand, -1.0])
        self._write_ctrl(self._target)
        mujoco.mj_forward(self.model, self.data)
        mujoco.mj_step(self.model, self.data, nstep=cfg.settle_steps)
        self.steps = 0
        self.succeeded = False
        self.also_result = {}
        self.outcome = ""
        self._outcomes.reset()
        return self.observation()

    def _place(self, name: str, x: float, y: float, yaw: float) -> None:
        if name in self._mocap:
            mid = self._mocap[name]
            self.data.mocap_pos[mid] = (x, y, 0.0)
            self.data.mocap_quat[mid] = yaw_quat(yaw)
        else:
            a = self._qadr[name]
            self.data.qpos[a : a + 3] = (x, y, 0.0015)
            self.data.qpos[a + 3 : a + 7] = yaw_quat(yaw)

    def _distractor_poses(self, poses: dict[str, Pose], rng: np.random.Generator) -> dict[str, Pose]:
        """Distractors in free space: clear of every object and of the straight path from each
        object the task moves to its goal (App. A.6)."""
        segments = []
        goal = self.task.goal.target
        for p in self.task.pick:
            segments.append((np.array(poses[p][:2]), np.array(poses[goal][:2])))
        placed: dict[str, Pose] = {}
        fps = {n: self._built[n].footprint for n in poses}
        for d in DISTRACTORS:
            r = self._built[d.name].footprint
            for _ in range(5000):
                x, y = rng.uniform(-0.33 + r, 0.33 - r), rng.uniform(-0.2 + r, 0.24 - r)
                p = np.array([x, y])
                if any(math.hypot(x - px, y - py) < r + fps[n] + 0.02 for n, (px, py, _) in poses.items()):
                    continue
                if any(
                    math.hypot(x - px, y - py) < r + self._built[n].footprint + 0.02
                    for n, (px, py, _) in placed.items()
                ):
                    continue
                if any(_segment_distance(p, a, b) < r + 0.06 for a, b in segments):
                    continue
                placed[d.name] = (x, y, rng.uniform(-math.pi, math.pi))
                break
            else:  # no free spot: park it off the workspace edge, still in view
                placed[d.name] = (-0.4 + 0.1 * len(placed), 0.3, 0.0)
        return placed

    def _write_ctrl(self, target: np.ndarray) -> None:
        c = self.data.ctrl
        c[0:3] = target[0:3]
        c[3] = target[3]
        opening = FINGER_MAX * (1.0 - target[4]) / 2.0
        if self.attached is not None:  # the weld holds the object: the pads stay where they engaged
            opening = max(opening, self._hold / 2.0)
        c[4] = c[5] = opening

    def check_action(self, action) -> np.ndarray:
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (ACTION_DIM,):
            raise ValueError(f"action must have shape ({ACTION_DIM},), got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"action contains a non-finite value: {a.tolist()}")
        return a

    def step(self, action, render: bool = True) -> tuple[dict | None, float, bool, bool, dict]:
        """One control step toward the normalised target ``action`` (5,)."""
        a = self.check_action(action)
        if self.succeeded or self.steps >= self.config.time_limit:
            raise RuntimeError("step() called on a finished episode; call reset() first")
        cfg = self.config
        goal = denormalize_action(a)
        prev = self._target
        new = goal.copy()
        dt = 1.0 / cfg.control_hz
        move = goal[:3] - prev[:3]
        dist = float(np.linalg.norm(move))
        max_d = cfg.max_speed * dt
        if dist > max_d:
            new[:3] = prev[:3] + move * (max_d / dist)
        new[3] = prev[3] + np.clip(goal[3] - prev[3], -cfg.max_yaw_rate * dt, cfg.max_yaw_rate * dt)
        max_g = cfg.finger_speed * dt / FINGER_MAX  # opening = FINGER_MAX (1 - grip)
        new[4] = prev[4] + np.clip(goal[4] - prev[4], -max_g, max_g)
        if self.attached is not None and FINGER_MAX * (1.0 - new[4]) >= self._hold + RELEASE_MARGIN:
            self._release()  # the command opens past the held pads: let go before the fingers move
        segments = min(4, cfg.substeps)
        per = cfg.substeps // segments
        for k in range(segments):
            frac = (k + 1) / segments
            self._write_ctrl(prev + (new - prev) * frac)
            mujoco.mj_step(
                self.model, self.data, nstep=per if k < segments - 1 else cfg.substeps - per * (segments - 1)
            )
        self._target = new
        self.steps += 1
        self._assist(float(new[4]))
        success = self.check_success()
        reward = 1.0 if success and not self.succeeded else 0.0
        self.succeeded = self.succeeded or success
        terminated = success
        truncated = (not terminated) and self.steps >= cfg.time_limit
        self._outcomes.update(self)
        if terminated or truncated:
            self.outcome = self._outcomes.outcome(self, success)
        if (terminated or truncated) and self.also_score:
            self.also_result = {t: goal_success(self, get_task(t)) for t in self.also_score}
        obs = self.observation() if render else None
        return obs, reward, terminated, truncated, {"success": self.succeeded, "steps": self.steps}

    def step_chunk(self, actions) -> tuple[dict, float, bool, bool, dict]:
        """Execute up to H control steps of a chunk ``(H, 5)``; stop early at the end of the episode.
        Renders once, at the end (the policy sees observations at chunk boundaries)."""
        acts = np.asarray(actions, dtype=np.float64)
        if acts.ndim != 2 or acts.shape[1] != ACTION_DIM:
            raise ValueError(f"action chunk must have shape (H, {ACTION_DIM}), got {acts.shape}")
        if not np.all(np.isfinite(acts)):
            raise ValueError("action chunk contains a non-finite value")
        total, terminated, truncated, info = 0.0, False, False, {}
        executed = 0
        for a in acts:
            _, r, terminated, truncated, info = self.step(a, render=False)
            total += r
            executed += 1
            if terminated or truncated:
                break
        info = dict(info, executed=executed)
        return self.observation(), total, terminated, truncated, info

    # ---- observation and success
    def state_vector(self) -> np.ndarray:
        tcp = self.tcp_position()
        yaw = self.hand_yaw()
        norm = normalize_target(np.array([*tcp, yaw, 0.0]))
        return np.array(
            [norm[0], norm[1], norm[2], math.sin(yaw), math.cos(yaw), self.finger_opening() / (2 * FINGER_MAX)],
            dtype=np.float32,
        )

    def render(self, camera: str, size: int | None = None) -> np.ndarray:
        """RGB image (size, size, 3) uint8 from ``camera``."""
        size = size or self.config.image_size
        if self._renderer is None or self._renderer.height != size:
            if self._renderer is not None:
                self._renderer.close()
            self._renderer = make_renderer(self.model, size, size)
        self._renderer.update_scene(self.data, camera=camera)
        return self._renderer.render().copy()

    def observation(self) -> dict:
        obs = {"state": self.state_vector(), "instruction": self.instruction}
        if self._render:
            for cam in self.config.cameras:
                obs[cam] = self.render(cam)
        return obs

    def check_success(self) -> bool:
        return task_success(self)

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


def _segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    ab = b - a
    denom = float(ab @ ab)
    t = 0.0 if denom == 0 else float(np.clip((p - a) @ ab / denom, 0.0, 1.0))
    return float(np.linalg.norm(p - (a + t * ab)))
