"""Small versions for the probe's tests: one clean synthetic chain (built once per process) and
copies of its last version with a fault written into the episode files or stats.json."""

from __future__ import annotations

import atexit
import json
import shutil
import tempfile
from pathlib import Path

import h5py
import numpy as np

from democli.pipeline import RunOptions

RUN = RunOptions(workers=0, cache_dir=None)
EPISODES, SEED = 60, 5
_BASE: list[Path] = []


def base() -> Path:
    """synth (no faults) -> validate -> split -> normalize; the normalize version, built once."""
    if not _BASE:
        from democli.pipeline.normalize import normalize
        from democli.pipeline.split import split
        from democli.pipeline.validate import validate
        from democli.synth import synthesize

        root = Path(tempfile.mkdtemp(prefix="democli-probe-"))
        atexit.register(shutil.rmtree, root, True)
        synthesize(root / "raw", episodes=EPISODES, seed=SEED, faults="none")
        validate(root / "raw", out=root / "v1", run=RUN)
        split(root / "v1", out=root / "v2", run=RUN)
        normalize(root / "v2", out=root / "v3", run=RUN)
        _BASE.append(root / "v3")
    return _BASE[0]


def copy(dst: Path) -> Path:
    """A copy of the base version whose files can be rewritten (no links to the original)."""
    shutil.copytree(base(), dst, copy_function=shutil.copy2)
    return dst


def episodes(version: Path) -> list[Path]:
    return sorted((version / "episodes").glob("*.h5"))


def metadata(path: Path) -> dict:
    with h5py.File(path, "r") as f:
        return json.loads(f.attrs["metadata"])


def rewrite(path: Path, key: str, fn) -> None:
    with h5py.File(path, "r+") as f:
        f[key][...] = fn(f[key][()])


def lagged(dst: Path, lag: int) -> Path:
    """Every episode's actions shifted: recorded action[t] = true action[t - lag] (lag > 0: late)."""
    version = copy(dst)
    for path in episodes(version):
        for key in ("actions/delta_ee", "actions/gripper"):

            def shift(a):
                if lag > 0:
                    return np.concatenate([np.repeat(a[:1], lag, 0), a[:-lag]])
                return np.concatenate([a[-lag:], np.repeat(a[-1:], -lag, 0)])

            rewrite(path, key, shift)
    return version


def shuffled(dst: Path) -> Path:
    """Each episode's actions replaced by another episode's (the next one in id order, cut or padded)."""
    version = copy(dst)
    paths = episodes(version)
    actions = []
    for path in paths:
        with h5py.File(path, "r") as f:
            actions.append({k: f[k][()] for k in ("actions/delta_ee", "actions/gripper")})
    for i, path in enumerate(paths):
        donor = actions[(i + 7) % len(paths)]
        for key, a in donor.items():
            rewrite(path, key, lambda own, a=a: np.resize(a, own.shape).astype(own.dtype))
    return version


def restat(version: Path) -> Path:
    """Recompute stats.json from the (rewritten) train episodes, so only the injected fault differs."""
    from democli.pipeline.normalize import normalize

    stats = normalize(version, run=RUN).stats
    (version / "stats.json").write_text(json.dumps(stats, sort_keys=True))
    return version


def session_of_most_episodes(version: Path) -> tuple[str, list[Path]]:
    by: dict[str, list[Path]] = {}
    for path in episodes(version):
        by.setdefault(metadata(path)["session_id"], []).append(path)
    name = max(sorted(by), key=lambda s: len(by[s]))
    return name, by[name]


def action_bias(dst: Path, bias: float = 0.3) -> tuple[Path, str]:
    """One session's delta_ee[0] offset by ``bias``: a controller bias or a frame the policy cannot explain."""
    version = copy(dst)
    session, paths = session_of_most_episodes(version)
    for path in paths:
        rewrite(path, "actions/delta_ee", lambda a: a + np.array([bias, 0, 0, 0, 0, 0], a.dtype))
    return restat(version), session


def stats_scaled(dst: Path, key: str, factor: float) -> Path:
    """stats.json's std of ``key`` multiplied by ``factor`` (statistics in other units)."""
    version = copy(dst)
    stats = json.loads((version / "stats.json").read_text())
    feat = stats["features"][key]
    feat["std"] = [x * factor for x in feat["std"]]
    (version / "stats.json").write_text(json.dumps(stats, sort_keys=True))
    return version


def pose_offset(dst: Path, metres: float = 0.03) -> tuple[Path, str]:
    """One session's ee_pose x offset by ``metres``: its end-effector frame is not the others'."""
    version = copy(dst)
    session, paths = session_of_most_episodes(version)
    for path in paths:
        rewrite(path, "observations/ee_pose", lambda x: x + np.array([metres, 0, 0, 0, 0, 0, 0], x.dtype))
    return restat(version), session
