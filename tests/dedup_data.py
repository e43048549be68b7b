"""Action-only synthetic episodes with injected exact and near duplicates (known truth) for dedup."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from democli.formats.writer import write_episode
from democli.synth import make_episode


def write_actions(folder: Path, name: str, timestamps, actions: dict, metadata: dict, ee_pose=None) -> None:
    obs = {} if ee_pose is None else {"ee_pose": ee_pose}
    write_episode(
        Path(folder) / f"{name}.h5", timestamps=timestamps, observations=obs, actions=actions, metadata=metadata
    )


def near_copy(episode, rng, shift: int) -> tuple:
    """The same motion re-recorded: `shift` resting frames first, sub-millimetre sensor noise."""
    delta = episode.actions["delta_ee"].astype(np.float64)
    grip = episode.actions["gripper"]
    delta = np.concatenate([np.zeros((shift, delta.shape[1])), delta]) + rng.normal(0, 0.002, (len(delta) + shift, 6))
    grip = np.concatenate([np.repeat(grip[:1], shift, axis=0), grip])
    pose = episode.observations["ee_pose"]
    pose = np.concatenate([np.repeat(pose[:1], shift, axis=0), pose]).copy()
    pose[:, :3] += rng.normal(0, 0.0003, (len(pose), 3)).astype(np.float32)
    ts = episode.timestamps[0] - shift * 0.1 + np.arange(len(pose)) * 0.1
    return ts, {"delta_ee": np.clip(delta, -1, 1).astype(np.float32), "gripper": grip}, pose


def build(folder: Path, *, base: int = 30, exact: int = 3, near: int = 4, seed: int = 21) -> dict:
    """base distinct episodes (hard negatives of each other: same tasks, other starts), plus
    exact and near copies of some of them. Returns {copy id: original id} and the kinds."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    episodes = []
    for i in range(base):
        ep, _ = make_episode(seed, i)
        episodes.append(ep)
        write_actions(folder, f"ep_{i:03d}", ep.timestamps, ep.actions, ep.metadata, ep.observations["ee_pose"])
    truth = {}
    for k in range(exact):
        src = 2 * k + 1
        ep = episodes[src]
        write_actions(folder, f"zz_exact_{k}", ep.timestamps + 500.0, ep.actions, ep.metadata)
        truth[f"zz_exact_{k}"] = (f"ep_{src:03d}", "exact")
    for k in range(near):
        src = 2 * k + 10
        ts, actions, pose = near_copy(episodes[src], rng, shift=1 + k)
        write_actions(folder, f"zz_near_{k}", ts, actions, episodes[src].metadata, pose)
        truth[f"zz_near_{k}"] = (f"ep_{src:03d}", "near")
    return truth


def action_episode(seed: int, index: int):
    """Episode ``index`` of ``seed`` as ``generate`` draws its motion, without images, force or joints.

    Returns (timestamps, actions, ee_pose, metadata). Fast enough for tens of thousands of
    episodes: dedup compares actions only, so the rest of a full synthetic episode is not needed.
    """
    from democli.synth import episode as synth
    from democli.synth import motion

    rng = np.random.default_rng([seed, index])
    v, o, e = synth.coverage_cell(seed, index)
    variant = synth.VARIANTS[v]
    op_index = int(rng.integers(len(motion.OPERATORS)))
    operator = motion.OPERATORS[op_index]
    speed = min(0.3, operator.speed * rng.uniform(0.93, 1.07))
    plan, _scene = motion.make_plan(rng, operator, speed, motion.OBJECTS[variant], hz=synth.CONTROL_HZ)
    hz = synth.CONTROL_HZ
    n = int(math.floor(plan.duration * hz)) + 1
    t_rel = np.arange(n) / hz + rng.uniform(-synth.TICK_JITTER_S, synth.TICK_JITTER_S, n)
    t_cmd = np.append(t_rel, t_rel[-1] + 1.0 / hz)
    pos, yaw = motion.path(plan, t_cmd)
    roll, pitch = motion.tilt(plan, t_cmd)
    quat = motion.orientation(yaw, roll, pitch)
    delta = motion.delta_command(pos, quat)
    pose = np.concatenate([pos[:-1] + rng.normal(0.0, synth.POSITION_NOISE_M, (n, 3)), quat[:-1]], axis=1)
    gripper = motion.gripper_command(plan, t_rel)[:, None]
    metadata = {
        "task_id": synth.TASK_ID,
        "task_variant": variant,
        "language": synth.LANGUAGE[variant],
        "operator_id": operator.id,
        "environment_config": synth.ENVIRONMENTS[e],
        "object_id": f"{variant.split('_', 1)[1]}_{o + 1}",
        "success": True,
        "failure_mode": None,
    }
    actions = {"delta_ee": delta.astype(np.float32), "gripper": gripper.astype(np.float32)}
    return 1.7e9 + 40.0 * index + t_rel, actions, pose.astype(np.float32), metadata


def rerecord(timestamps, actions: dict, pose, rng, shift: int) -> tuple:
    """The same motion re-recorded without a reset: ``shift`` frames later (resting frames
    prepended) or earlier (a negative shift drops the first frames, which rest), with 0.002 action
    noise and 0.3 mm position noise."""
    delta = actions["delta_ee"].astype(np.float64)
    grip = actions["gripper"]
    if shift >= 0:
        delta = np.concatenate([np.zeros((shift, delta.shape[1])), delta])
        grip = np.concatenate([np.repeat(grip[:1], shift, axis=0), grip])
        pose = np.concatenate([np.repeat(pose[:1], shift, axis=0), pose])
        ts = timestamps[0] - shift * 0.1 + np.arange(len(pose)) * 0.1
    else:
        delta, grip, pose, ts = delta[-shift:], grip[-shift:], pose[-shift:], timestamps[-shift:]
    delta = delta + rng.normal(0, 0.002, delta.shape)
    pose = pose.copy()
    pose[:, :3] += rng.normal(0, 0.0003, (len(pose), 3)).astype(np.float32)
    return ts, {"delta_ee": np.clip(delta, -1, 1).astype(np.float32), "gripper": grip}, pose
