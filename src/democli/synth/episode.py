"""One clean synthetic episode: who recorded it, where, and every array it holds."""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from . import motion, render

TASK_ID = "tabletop-pick-place"
VARIANTS = ("pick_mug", "pick_block", "pick_bottle")
LANGUAGE = {
    "pick_mug": "pick up the mug and put it on the mat",
    "pick_block": "pick up the block and put it on the mat",
    "pick_bottle": "pick up the bottle and put it on the mat",
}
ENVIRONMENTS = ("table_a", "table_b", "table_c")
SESSIONS_PER_OPERATOR = 6
FAILURE_RATE = 0.05
FAILURE_MODES = ("grasp_slip", "missed_grasp")
CONTROL_HZ = 10.0
TICK_JITTER_S = 0.002
POSITION_NOISE_M = 0.0002
JOINT_NOISE_RAD = 0.0001
FORCE_HZ = 100.0
FORCE_JITTER_S = 0.001
EPOCH = 1.7e9

# Streams a seed's episodes draw from besides their own default_rng([seed, index]); a
# spawn key keeps them apart from every episode's stream.
_SESSIONS_KEY = 2
_CELLS_KEY = 3


@dataclass
class Episode:
    """An episode's content as the writer takes it, plus what only the generator knows."""

    timestamps: np.ndarray
    observations: dict
    observation_timestamps: dict
    actions: dict
    raw: dict
    metadata: dict | str | None
    truth_position: np.ndarray  # (T, 3) noise-free ee position at each timestamp
    plan: motion.Plan
    hz: float
    t0: float  # the clock's nominal first tick, before jitter

    @property
    def frames(self) -> int:
        return len(self.timestamps)

    def keep_frames(self, keep: np.ndarray) -> None:
        """Keep only the control frames selected by ``keep`` in every per-frame array."""
        self.timestamps = self.timestamps[keep]
        self.truth_position = self.truth_position[keep]
        for group in (self.observations, self.observation_timestamps, self.actions):
            for key in group:
                group[key] = group[key][keep]


@lru_cache(maxsize=8)
def session_table(seed: int) -> dict:
    """Per (operator, session): start time, speed of the day, force-sensor bias (read-only)."""
    rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(_SESSIONS_KEY,)))
    table = {}
    for o in range(len(motion.OPERATORS)):
        for s in range(SESSIONS_PER_OPERATOR):
            table[o, s] = {
                "start": EPOCH + rng.uniform(0.0, 1.5e7),
                "speed": rng.uniform(0.95, 1.05),
                "force_bias": rng.normal(0.0, [0.5, 0.5, 0.8, 0.02, 0.02, 0.01]),
            }
    return table


def coverage_cell(seed: int, index: int) -> tuple[int, int, int]:
    """(variant, object, environment) for an episode.

    Episodes walk through the 27 cells in a fresh shuffled order per block of 27, so any
    81 consecutive episodes fill every coverage cell three times (the contract's minimum).
    """
    cells = len(VARIANTS) * 3 * len(ENVIRONMENTS)
    block, offset = divmod(index, cells)
    rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(_CELLS_KEY, block)))
    cell = int(rng.permutation(cells)[offset])
    return cell // 9, (cell // 3) % 3, cell % 3


def generate(
    seed: int,
    index: int,
    *,
    hz: float = CONTROL_HZ,
    min_duration: float = 0.0,
    idle_pause: bool = False,
    tick_hook=None,
) -> tuple[Episode, np.random.Generator]:
    """Generate episode ``index`` clean; returns it with its generator, for fault draws.

    ``tick_hook(rng, jitter)`` may adjust the clock jitter before anything is sampled
    on it (a fault that needs particular timestamps).
    """
    rng = np.random.default_rng([seed, index])
    sessions = session_table(seed)
    v, o, e = coverage_cell(seed, index)
    variant, env = VARIANTS[v], ENVIRONMENTS[e]
    object_id = f"{variant.split('_', 1)[1]}_{o + 1}"
    op_index = int(rng.integers(len(motion.OPERATORS)))
    operator = motion.OPERATORS[op_index]
    # Each operator has two sessions at each table; a session is one sitting at one table.
    here = [s for s in range(SESSIONS_PER_OPERATOR) if (op_index + s) % len(ENVIRONMENTS) == e]
    s_index = here[int(rng.integers(len(here)))]
    session = sessions[op_index, s_index]
    success = not rng.random() < FAILURE_RATE
    failure_mode = None if success else FAILURE_MODES[int(rng.integers(len(FAILURE_MODES)))]

    obj = motion.OBJECTS[variant]
    speed = min(0.3, operator.speed * session["speed"] * rng.uniform(0.93, 1.07))
    plan, scene = motion.make_plan(rng, operator, speed, obj, hz=hz, min_duration=min_duration, idle_pause=idle_pause)

    n = int(math.floor(plan.duration * hz)) + 1
    jitter = rng.uniform(-TICK_JITTER_S, TICK_JITTER_S, n)
    if tick_hook is not None:
        tick_hook(rng, jitter)
    t_rel = np.arange(n) / hz + jitter
    t0 = session["start"] + 40.0 * index + rng.uniform(0.0, 10.0)
    timestamps = t0 + t_rel

    # One extra tick past the end gives the last frame its next-step command.
    t_cmd = np.append(t_rel, t_rel[-1] + 1.0 / hz)
    pos, yaw = motion.path(plan, t_cmd)
    roll, pitch = motion.tilt(plan, t_cmd)
    quat = motion.orientation(yaw, roll, pitch)
    delta = motion.delta_command(pos, quat)
    if plan.pause_frames is not None:
        a, b = plan.pause_frames
        delta[a : b + 1] = 0.0  # nothing is commanded while the operator waits
    pos, yaw, roll, pitch, quat = pos[:-1], yaw[:-1], roll[:-1], pitch[:-1], quat[:-1]

    ee_pose = np.concatenate([pos + rng.normal(0.0, POSITION_NOISE_M, pos.shape), quat], axis=1)
    joints = motion.joint_positions(pos, yaw, roll, pitch) + rng.normal(0.0, JOINT_NOISE_RAD, (n, 7))
    gripper = motion.gripper_command(plan, t_rel)[:, None]

    holding = _holding(rng, plan, failure_mode)
    obj_pos, obj_yaw = _object_track(plan, scene, obj, holding, t_rel)
    wrist, external = render.render(
        rng,
        env=env,
        object_id=object_id,
        shape=obj.shape,
        radius=obj.radius,
        height=obj.height,
        ee=pos,
        yaw=yaw,
        opening=_finger_opening(plan, t_rel),
        obj=obj_pos,
        obj_yaw=obj_yaw,
        target_xy=scene["target_xy"],
    )

    latency = rng.uniform(0.003, 0.008, 2)
    capture = {
        "image_wrist": timestamps + latency[0] + rng.uniform(-0.001, 0.001, n),
        "image_external": timestamps + latency[1] + rng.uniform(-0.001, 0.001, n),
    }
    force = _wrist_force(rng, plan, holding, obj, session["force_bias"], t0, t_rel)

    metadata = {
        "task_id": TASK_ID,
        "task_variant": variant,
        "language": LANGUAGE[variant],
        "operator_id": operator.id,
        "session_id": f"{operator.id}-s{s_index + 1:02d}",
        "environment_config": env,
        "object_id": object_id,
        "success": success,
        "failure_mode": failure_mode,
    }
    episode = Episode(
        timestamps=timestamps,
        observations={
            "image_wrist": wrist,
            "image_external": external,
            "joint_positions": joints.astype(np.float32),
            "ee_pose": ee_pose.astype(np.float32),
        },
        observation_timestamps=capture,
        actions={"delta_ee": delta.astype(np.float32), "gripper": gripper.astype(np.float32)},
        raw={"wrist_force": force},
        metadata=metadata,
        truth_position=pos,
        plan=plan,
        hz=hz,
        t0=t0,
    )
    return episode, rng


def _holding(rng: np.random.Generator, plan: motion.Plan, failure_mode: str | None) -> tuple[float, float]:
    """When the object is actually in the gripper (empty interval for a missed grasp)."""
    start = plan.close_time + 0.15
    if failure_mode == "missed_grasp":
        return start, start
    if failure_mode == "grasp_slip":
        t0, t1 = plan.transport
        return start, t0 + rng.uniform(0.2, 0.7) * (t1 - t0)
    return start, plan.open_time + 0.1


def _finger_opening(plan: motion.Plan, t: np.ndarray) -> np.ndarray:
    # The fingers take ~0.3 s to travel after the command changes.
    closing = np.clip((t - plan.close_time) / 0.3, 0.0, 1.0)
    opening = np.clip((t - plan.open_time) / 0.3, 0.0, 1.0)
    return 1.0 - closing + opening


def _object_track(
    plan: motion.Plan, scene: dict, obj: motion.ObjectModel, holding: tuple[float, float], t: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    start, end = holding
    rest = np.array([*scene["object_xy"], 0.0])
    yaw0 = scene["grasp_yaw"]
    if end <= start:
        return np.broadcast_to(rest, (len(t), 3)).copy(), np.full(len(t), yaw0)
    grasp_pos, grasp_yaw = motion.path(plan, np.array([start]))
    offset = rest - grasp_pos[0]
    drop_pos, drop_yaw = motion.path(plan, np.array([end]))
    placed = drop_pos[0] + offset
    placed[2] = 0.0
    ee, ee_yaw = motion.path(plan, t)
    held = (t >= start) & (t < end)
    after = t >= end
    pos = np.where(held[:, None], ee + offset, np.where(after[:, None], placed, rest))
    yaw = np.where(held, yaw0 + ee_yaw - grasp_yaw[0], np.where(after, yaw0 + drop_yaw[0] - grasp_yaw[0], yaw0))
    return pos, yaw


def _wrist_force(
    rng: np.random.Generator,
    plan: motion.Plan,
    holding: tuple[float, float],
    obj: motion.ObjectModel,
    bias: np.ndarray,
    t0: float,
    t_rel: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """A 6-axis wrist force/torque stream at 100 Hz on its own clock, covering the episode."""
    first, last = t_rel[0] - 0.05, t_rel[-1] + 0.05
    n = int(math.floor((last - first) * FORCE_HZ)) + 1
    t = first + np.arange(n) / FORCE_HZ + rng.uniform(-FORCE_JITTER_S, FORCE_JITTER_S, n)
    pos, _ = motion.path(plan, t)
    accel = np.gradient(np.gradient(pos, t, axis=0), t, axis=0)
    start, end = holding
    held = ((t >= start) & (t < end)).astype(np.float64)
    mass = obj.mass * held
    force = -mass[:, None] * (accel + np.array([0.0, 0.0, 9.81]))
    # A brief squeeze transient as the fingers close on the object.
    squeeze = np.exp(-0.5 * ((t - plan.close_time - 0.2) / 0.05) ** 2) * (end > start)
    force[:, 2] -= 4.0 * squeeze
    lever = np.array([0.0, 0.0, 0.06])
    torque = np.cross(lever, force)
    data = np.concatenate([force, torque], axis=1) + bias
    data += rng.normal(0.0, [0.04, 0.04, 0.06, 0.002, 0.002, 0.001], data.shape)
    return data.astype(np.float32), t0 + t
