"""Synthetic pick-and-place recordings with injected faults and their ground truth.

``synthesize`` writes a raw folder (not a version) that the rest of democli can be run on
and measured against:

    out/episode_000000.h5 …    canonical episode files (DESIGN §3)
    out/contract.yaml          the reference contract they follow
    out/faults.json            what was injected where: the findings validate must produce
    out/phases.json            each episode's true sub-task segments (reach, grasp, transport, place)

Episode i is drawn from ``np.random.default_rng([seed, i])`` alone, so the bytes depend on
the seed and never on ``workers``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import numpy as np

from ..errors import OutputExistsError, UsageError
from .episode import generate
from .faults import DEFAULT_RATE, FAULT_KINDS, Injection, assign, parse_faults

__all__ = ["FAULT_KINDS", "DEFAULT_RATE", "SynthResult", "make_episode", "parse_faults", "phase_truth", "synthesize"]

PHASES = ("reach", "grasp", "transport", "place")

CONTRACT = "tabletop-pick-place.yaml"


@dataclass
class SynthResult:
    path: Path
    episodes: int
    faults: list[dict] = field(default_factory=list)


def episode_id(index: int) -> str:
    return f"episode_{index:06d}"


def make_episode(seed: int, index: int, kind: str | None = None):
    """Episode ``index`` of ``seed`` in memory, with ``kind`` injected: (Episode, Injection|None)."""
    injection = Injection(kind) if kind else None
    episode, rng = generate(seed, index, **(injection.options() if injection else {}))
    if injection:
        injection.apply(episode, rng)
    return episode, injection


def phase_truth(episode) -> dict:
    """The generator's own sub-task segments, in frames of the episode as written.

    reach ends when the gripper is commanded closed; grasp (close, hold, lift) ends when the
    lift stops and transport starts; transport ends when the hand stops over the target and
    place (descend, release, retreat) runs to the last frame. A boundary is the first frame
    at or after the plan's time, so dropped frames shift it the way they shift the data.
    """
    plan = episode.plan
    t = np.asarray(episode.timestamps, dtype=np.float64) - episode.t0
    n = len(t)
    first = [int(min(n, np.searchsorted(t, x))) for x in (plan.close_time, plan.transport[0], plan.transport[1])]
    starts = [0, *first]
    ends = [*(s - 1 for s in first), n - 1]
    return {
        "frames": n,
        "segments": [{"label": label, "start": a, "end": b} for label, a, b in zip(PHASES, starts, ends)],
    }


def synthesize(out: Path, *, episodes: int, seed: int = 0, faults: str = "none", workers: int = 1) -> SynthResult:
    """Write ``episodes`` synthetic episodes into the new folder ``out``.

    ``faults``: ``none``, ``all`` (every kind exactly once on distinct episodes when there
    are at least as many episodes as kinds, otherwise every kind at the default rate),
    ``kind=rate,…`` or ``kind,…`` (default rate 0.03). One fault per faulty episode.
    """
    out = Path(out)
    if episodes < 0:
        raise UsageError(f"--episodes must be 0 or more, got {episodes}")
    if seed < 0:
        raise UsageError(f"--seed must be 0 or more, got {seed}")
    if workers < 1:
        raise UsageError(f"--workers must be 1 or more, got {workers}")
    rates = parse_faults(faults)
    if out.exists() or out.is_symlink():
        raise OutputExistsError(f"{out} already exists", hint="choose another folder")
    kinds = assign(faults, rates, episodes, seed)

    from democli.version import AtomicFolder

    # The one atomic output: a temporary folder beside OUT under OUT's lock, renamed into place.
    with AtomicFolder(out, kind="synthetic folder") as folder:
        jobs = [(seed, i, kinds[i], str(folder.root)) for i in range(episodes)]
        if workers == 1 or episodes < 2:
            pairs = [_write_one(job) for job in jobs]
        else:
            pairs = _run_pool(jobs, workers)
        records = [record for record, _ in pairs]
        folder.write_bytes("contract.yaml", resources.files("democli").joinpath("contracts", CONTRACT).read_bytes())
        truth = [r for r in records if r is not None]
        folder.write_document("faults.json", {"seed": seed, "episodes": episodes, "faults": truth})
        phases = {episode_id(i): truth_i for i, (_, truth_i) in enumerate(pairs)}
        folder.write_document("phases.json", {"seed": seed, "phases": list(PHASES), "episodes": phases})
        folder.commit()
    return SynthResult(path=out, episodes=episodes, faults=truth)


def _run_pool(jobs: list, workers: int) -> list:
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    # spawn: workers start clean on every platform, with nothing inherited from the caller.
    context = multiprocessing.get_context("spawn")
    chunk = max(1, len(jobs) // (workers * 8))
    with ProcessPoolExecutor(max_workers=workers, mp_context=context) as pool:
        return list(pool.map(_write_one, jobs, chunksize=chunk))


def write_one(folder: Path, seed: int, index: int, kind: str | None = None) -> dict | None:
    """Write episode ``index`` of ``seed`` into ``folder`` with ``kind`` injected; its ground truth."""
    return _write(folder, seed, index, kind)[0]


def _write(folder: Path, seed: int, index: int, kind: str | None) -> tuple[dict | None, dict]:
    from ..formats.writer import write_episode

    episode, injection = make_episode(seed, index, kind)
    path = Path(folder) / f"{episode_id(index)}.h5"
    write_episode(
        path,
        timestamps=episode.timestamps,
        observations=episode.observations,
        actions=episode.actions,
        metadata=episode.metadata,
        observation_timestamps=episode.observation_timestamps,
        raw=episode.raw,
    )
    phases = phase_truth(episode)
    if injection is None:
        return None, phases
    injection.after_write(path)
    return injection.record(episode_id(index)), phases


def _write_one(job: tuple) -> tuple[dict | None, dict]:
    seed, index, kind, folder = job
    return _write(Path(folder), seed, index, kind)
