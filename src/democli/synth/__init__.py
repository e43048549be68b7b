"""Synthetic pick-and-place recordings with injected faults and their ground truth.

``synthesize`` writes a raw folder (not a version) that the rest of democli can be run on
and measured against:

    out/episode_000000.h5 …    canonical episode files (DESIGN §3)
    out/contract.yaml          the reference contract they follow
    out/faults.json            what was injected where: the findings validate must produce

Episode i is drawn from ``np.random.default_rng([seed, i])`` alone, so the bytes depend on
the seed and never on ``workers``.
"""

from __future__ import annotations

import json
import os
import secrets
import shutil
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

from ..errors import OutputExistsError, UsageError
from .episode import generate
from .faults import DEFAULT_RATE, FAULT_KINDS, Injection, assign, parse_faults

__all__ = ["FAULT_KINDS", "DEFAULT_RATE", "SynthResult", "make_episode", "parse_faults",
           "synthesize"]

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


def synthesize(out: Path, *, episodes: int, seed: int = 0, faults: str = "none",
               workers: int = 1) -> SynthResult:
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

    out.parent.mkdir(parents=True, exist_ok=True)
    # Named by hand rather than by mkdtemp, so the folder gets the user's usual permissions.
    tmp = out.with_name(f".{out.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp")
    tmp.mkdir()
    try:
        jobs = [(seed, i, kinds[i], str(tmp)) for i in range(episodes)]
        if workers == 1 or episodes < 2:
            records = [_write_one(job) for job in jobs]
        else:
            records = _run_pool(jobs, workers)
        (tmp / "contract.yaml").write_bytes(
            resources.files("democli").joinpath("contracts", CONTRACT).read_bytes())
        truth = [r for r in records if r is not None]
        text = json.dumps({"seed": seed, "episodes": episodes, "faults": truth},
                          indent=2, sort_keys=True)
        (tmp / "faults.json").write_text(text + "\n", encoding="utf-8")
        if out.exists() or out.is_symlink():
            raise OutputExistsError(f"{out} already exists", hint="choose another folder")
        os.rename(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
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
    from ..formats.writer import write_episode

    episode, injection = make_episode(seed, index, kind)
    path = Path(folder) / f"{episode_id(index)}.h5"
    write_episode(path, timestamps=episode.timestamps, observations=episode.observations,
                  actions=episode.actions, metadata=episode.metadata,
                  observation_timestamps=episode.observation_timestamps, raw=episode.raw)
    if injection is None:
        return None
    injection.after_write(path)
    return injection.record(episode_id(index))


def _write_one(job: tuple) -> dict | None:
    seed, index, kind, folder = job
    return write_one(Path(folder), seed, index, kind)
