"""Teleoperation-like end-effector motion for one pick-and-place episode.

The hand path is a chain of minimum-jerk segments between waypoints, the way a person
moves a VR controller from one intention to the next and stops in between. Segment times
come from a peak-speed limit, so the peak jerk of a segment (60·d/T³) stays far below the
contract's 50 m/s³: with T ≥ 0.8 s and d ≤ 0.35 m it is at most ~41 m/s³, and the speed
limit pushes real segments to a fraction of that.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

MIN_SEGMENT_S = 0.8
MAX_SEGMENT_M = 0.35
YAW_RATE = 1.0  # rad/s, the operator's peak wrist turn rate
DURATION_S = (6.3, 14.7)  # clean episodes, inside the brief's 6-15 s with jitter to spare
PAUSE_FRAMES = 40  # the idle_pause fault: 4.0 s at 10 Hz
# delta_ee is a normalised command: these per-step sizes map to 1.0. The peak speed
# (≤ 0.3 m/s) and turn rate (≤ 1 rad/s) keep clean commands below ~0.8 and ~0.6.
TRANSLATION_PER_UNIT = 0.04  # m per control step
ROTATION_PER_UNIT = 0.2  # rad per control step


@dataclass(frozen=True)
class Operator:
    id: str
    speed: float  # m/s, peak hand speed
    approach: float  # m, hover height above the object's top before descending
    hold: float  # s, how long they keep the gripper closed before lifting


OPERATORS = (
    Operator("op1", speed=0.27, approach=0.07, hold=0.45),
    Operator("op2", speed=0.235, approach=0.10, hold=0.55),
    Operator("op3", speed=0.215, approach=0.12, hold=0.50),
    Operator("op4", speed=0.195, approach=0.085, hold=0.60),
    Operator("op5", speed=0.18, approach=0.135, hold=0.50),
)


@dataclass(frozen=True)
class ObjectModel:
    shape: str
    height: float  # m, top of the object above the table
    radius: float  # m, footprint
    grasp_z: float  # m, end-effector height when grasping it
    mass: float  # kg


OBJECTS = {
    "pick_mug": ObjectModel("mug", height=0.095, radius=0.040, grasp_z=0.055, mass=0.32),
    "pick_block": ObjectModel("block", height=0.050, radius=0.025, grasp_z=0.025, mass=0.12),
    "pick_bottle": ObjectModel("bottle", height=0.160, radius=0.032, grasp_z=0.090, mass=0.45),
}


@dataclass
class Plan:
    """Waypoints and their times; everything in seconds from the episode's first tick."""

    knots: np.ndarray  # (S+1,) segment boundaries
    points: np.ndarray  # (S+1, 3) end-effector positions, m
    yaws: np.ndarray  # (S+1,) rad
    close_time: float  # gripper commanded closed
    open_time: float  # gripper commanded open again
    transport: tuple[float, float]
    duration: float
    wobble: np.ndarray  # (2, 3): roll/pitch amplitude, frequency, phase
    pauses: list[tuple[float, float]] = field(default_factory=list)
    pause_frames: tuple[int, int] | None = None

    def active_time(self, t: np.ndarray) -> np.ndarray:
        """Time with the inserted pauses taken out, so hand tremor freezes during a pause."""
        out = np.array(t, dtype=np.float64)
        for start, end in self.pauses:
            out -= np.clip(t - start, 0.0, end - start)
        return out


def segment_time(rng: np.random.Generator, distance: float, turn: float, speed: float) -> float:
    # 1.875·d/T is the peak speed of a minimum-jerk move; people rarely hit their limit.
    base = max(MIN_SEGMENT_S, 1.875 * distance / speed, 1.875 * abs(turn) / YAW_RATE)
    return base * (1.0 + rng.uniform(0.0, 0.15))


def make_plan(
    rng: np.random.Generator,
    operator: Operator,
    speed: float,
    obj: ObjectModel,
    *,
    hz: float,
    min_duration: float = 0.0,
    idle_pause: bool = False,
) -> tuple[Plan, dict]:
    """Draw a scene (object, target, start) and the operator's path through it."""
    start = np.array([0.42 + rng.uniform(-0.03, 0.03), rng.uniform(-0.04, 0.04), 0.30 + rng.uniform(-0.02, 0.02)])
    obj_xy = np.array([rng.uniform(0.38, 0.60), rng.uniform(-0.20, 0.20)])
    while True:
        r, a = rng.uniform(0.14, 0.28), rng.uniform(-math.pi, math.pi)
        target_xy = obj_xy + r * np.array([math.cos(a), math.sin(a)])
        if 0.36 <= target_xy[0] <= 0.62 and -0.22 <= target_xy[1] <= 0.22:
            break
    yaw0 = rng.uniform(-0.2, 0.2)
    grasp_yaw = rng.uniform(-0.7, 0.7)
    place_yaw = float(np.clip(grasp_yaw + rng.uniform(-0.5, 0.5), -0.9, 0.9))
    hover = obj.height + operator.approach + rng.uniform(-0.01, 0.01)
    lift = hover + rng.uniform(0.0, 0.03)

    points = [start]
    yaws = [yaw0]
    times: list[float] = []
    marks: dict[str, int] = {}

    def hold(seconds: float) -> None:
        points.append(points[-1])
        yaws.append(yaws[-1])
        times.append(seconds)

    def move(p, yaw: float) -> None:
        p = np.asarray(p, dtype=np.float64)
        distance = float(np.linalg.norm(p - points[-1]))
        pieces = max(1, math.ceil(distance / MAX_SEGMENT_M))
        p0, y0 = points[-1], yaws[-1]
        for k in range(1, pieces + 1):
            points.append(p0 + (p - p0) * k / pieces)
            yaws.append(y0 + (yaw - y0) * k / pieces)
            times.append(segment_time(rng, distance / pieces, (yaw - y0) / pieces, speed))

    hold(rng.uniform(0.3, 0.6))  # operator settles
    move([*obj_xy, hover], grasp_yaw)
    move([*obj_xy, obj.grasp_z], grasp_yaw)
    marks["close"] = len(times)
    hold(operator.hold + rng.uniform(-0.08, 0.08))
    move([*obj_xy, lift], grasp_yaw)
    marks["transport"] = len(times)
    if idle_pause:
        # Stop mid-transport (a separate min-jerk move each side) so the pause adds no jerk.
        move([*((obj_xy + target_xy) / 2), lift], (grasp_yaw + place_yaw) / 2)
        marks["pause"] = len(times)
        move([*target_xy, lift], place_yaw)
    else:
        move([*target_xy, lift], place_yaw)
    marks["transport_end"] = len(times)
    move([*target_xy, obj.grasp_z], place_yaw)
    marks["open"] = len(times)
    hold(rng.uniform(0.2, 0.4))
    home = np.array([0.42, 0.0, 0.30])
    retreat = np.array([*target_xy, obj.grasp_z + rng.uniform(0.08, 0.14)])
    retreat[:2] += (home[:2] - target_xy) * rng.uniform(0.0, 0.25)
    move(retreat, place_yaw)
    hold(rng.uniform(0.3, 0.6))

    durations = np.array(times)
    low, high = max(DURATION_S[0], min_duration), DURATION_S[1]
    total = durations.sum()
    if total < low or total > high:
        # A slower or quicker day for this operator; stretching keeps every move smooth.
        durations *= min(max(total, low), high) / total
    knots = np.concatenate([[0.0], np.cumsum(durations)])
    points_a, yaws_a = np.array(points), np.array(yaws)
    pauses: list[tuple[float, float]] = []
    pause_frames = None
    if idle_pause:
        # Align the stop with the control grid, half a period before a tick, so exactly
        # PAUSE_FRAMES ticks (jitter is ±2 ms) fall inside the frozen stretch.
        j = marks["pause"]
        end = knots[j]
        tick = math.ceil(end * hz - 0.5)
        shift = (tick + 0.5) / hz - end
        knots[j:] += shift
        pause = PAUSE_FRAMES / hz
        knots = np.concatenate([knots[: j + 1], knots[j:] + pause])
        points_a = np.insert(points_a, j, points_a[j], axis=0)
        yaws_a = np.insert(yaws_a, j, yaws_a[j])
        pauses.append((knots[j], knots[j + 1]))
        pause_frames = (tick + 1, tick + PAUSE_FRAMES)
        for name in ("transport_end", "open"):
            marks[name] += 1
    wobble = np.array(
        [
            [rng.uniform(0.012, 0.035), rng.uniform(0.1, 0.3), rng.uniform(0, 6.3)],
            [rng.uniform(0.012, 0.035), rng.uniform(0.1, 0.3), rng.uniform(0, 6.3)],
        ]
    )
    plan = Plan(
        knots=knots,
        points=points_a,
        yaws=yaws_a,
        close_time=float(knots[marks["close"]]),
        open_time=float(knots[marks["open"]]),
        transport=(float(knots[marks["transport"]]), float(knots[marks["transport_end"]])),
        duration=float(knots[-1]),
        wobble=wobble,
        pauses=pauses,
        pause_frames=pause_frames,
    )
    scene = {"object_xy": obj_xy, "target_xy": target_xy, "grasp_yaw": grasp_yaw}
    return plan, scene


def path(plan: Plan, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Noise-free end-effector position (N, 3) and yaw (N,) at times t (clamped to the plan)."""
    t = np.asarray(t, dtype=np.float64)
    last = len(plan.knots) - 2
    idx = np.clip(np.searchsorted(plan.knots, t, side="right") - 1, 0, last)
    t0 = plan.knots[idx]
    tau = np.clip((t - t0) / (plan.knots[idx + 1] - t0), 0.0, 1.0)
    s = tau**3 * (10.0 - 15.0 * tau + 6.0 * tau**2)
    pos = plan.points[idx] + (plan.points[idx + 1] - plan.points[idx]) * s[:, None]
    yaw = plan.yaws[idx] + (plan.yaws[idx + 1] - plan.yaws[idx]) * s
    return pos, yaw


def tilt(plan: Plan, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Slow roll and pitch tremor of the operator's hand (rad)."""
    a = plan.active_time(t)
    amp, freq, phase = plan.wobble.T
    roll = amp[0] * np.sin(2 * math.pi * freq[0] * a + phase[0])
    pitch = amp[1] * np.sin(2 * math.pi * freq[1] * a + phase[1])
    return roll, pitch


def gripper_command(plan: Plan, t: np.ndarray) -> np.ndarray:
    closed = (t >= plan.close_time) & (t < plan.open_time)
    return np.where(closed, 0.0, 1.0)


# Quaternions are (x, y, z, w), as the contract's ee_pose stores them.


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ax, ay, az, aw = np.moveaxis(a, -1, 0)
    bx, by, bz, bw = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ],
        axis=-1,
    )


def quat_conj(q: np.ndarray) -> np.ndarray:
    return q * np.array([-1.0, -1.0, -1.0, 1.0])


def axis_quat(axis: int, angle: np.ndarray) -> np.ndarray:
    angle = np.asarray(angle, dtype=np.float64)
    q = np.zeros(angle.shape + (4,))
    q[..., axis] = np.sin(angle / 2)
    q[..., 3] = np.cos(angle / 2)
    return q


def orientation(yaw: np.ndarray, roll: np.ndarray, pitch: np.ndarray) -> np.ndarray:
    """Gripper pointing down (π about x), turned by yaw about the base z, tilted by tremor."""
    q = quat_mul(axis_quat(2, yaw), axis_quat(0, math.pi + roll))
    return quat_mul(q, axis_quat(1, pitch))


def rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    qv = np.concatenate([v, np.zeros(v.shape[:-1] + (1,))], axis=-1)
    return quat_mul(quat_mul(q, qv), quat_conj(q))[..., :3]


def rotvec(q: np.ndarray) -> np.ndarray:
    q = np.where(q[..., 3:4] < 0, -q, q)
    s = np.linalg.norm(q[..., :3], axis=-1)
    angle = 2.0 * np.arctan2(s, q[..., 3])
    # angle/s → 2 as s → 0; the ratio is well-behaved, the division is not.
    scale = np.where(s > 1e-12, angle / np.maximum(s, 1e-12), 2.0)
    return q[..., :3] * scale[..., None]


def delta_command(pos: np.ndarray, quat: np.ndarray) -> np.ndarray:
    """Normalised next-step command in the end-effector frame: (N+1) poses → (N, 6)."""
    q_now, q_next = quat[:-1], quat[1:]
    translation = rotate(quat_conj(q_now), pos[1:] - pos[:-1]) / TRANSLATION_PER_UNIT
    rotation = rotvec(quat_mul(quat_conj(q_now), q_next)) / ROTATION_PER_UNIT
    return np.concatenate([translation, rotation], axis=-1)


def joint_positions(pos: np.ndarray, yaw: np.ndarray, roll: np.ndarray, pitch: np.ndarray) -> np.ndarray:
    """A smooth stand-in for inverse kinematics; stays within about ±2.4 rad."""
    x, y, z = pos[:, 0], pos[:, 1], pos[:, 2]
    r = np.hypot(x, y) - 0.3
    h = z - 0.2
    base = np.arctan2(y, x)
    return np.stack(
        [
            base,
            -0.4 + 2.2 * r - 1.1 * h,
            0.15 * np.sin(1.3 * yaw) + 0.3 * y,
            -2.3 + 1.9 * r + 1.2 * h,
            0.1 * np.sin(base) + 2.0 * roll,
            1.9 + 0.8 * r + 0.9 * h + pitch,
            0.785 + yaw - base,
        ],
        axis=-1,
    )
