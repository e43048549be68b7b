"""probe: train a small behaviour-cloning policy on the train split and judge the dataset by it.

The map reads each train and val episode's state and action vectors (the contract's
``export:`` block) in a worker; the driver folds them in episode-id order into the training
set, trains, and turns what it sees into P findings and T112 (docs/probe.md).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

import numpy as np

from democli import __version__
from democli.contract import Contract
from democli.errors import InputError, UsageError
from democli.exporters.vectors import Layout, concat, layout_of, metadata_of
from democli.formats import Input, open_episode
from democli.formats.episode import EpisodeRef
from democli.stages.base import version_splits
from democli.pipeline import (
    RunOptions,
    VersionPlan,
    carried_sidecars,
    failed,
    open_stage,
    parent_ref,
    run_map_ordered,
    stage_report,
    write_version,
)
from democli.pipeline.split import same_episodes_plan
from democli.stages import probe as stage
from democli.version import has_sidecar, read_sidecar

Episodes = Sequence[tuple[np.ndarray, np.ndarray]]  # (state, action) frames of each episode
Scalers = tuple[Callable[[np.ndarray], np.ndarray], ...]  # state, state change, action

MAX_FRAMES = 200_000  # train + val frames read; beyond it, evenly spaced episodes of each split
GROUP_FIELDS = ("session_id", "operator_id")


@dataclass
class ProbeResult:
    report: dict[str, Any]
    probe: dict[str, Any]
    out: Path | None = None
    cleaned: list[Path] = field(default_factory=list)


@dataclass(frozen=True)
class ProbeContext:
    root: str
    layout: Layout
    contract: Contract


def episode_vectors(ctx: ProbeContext, ref: EpisodeRef) -> dict[str, Any]:
    """One episode's (T, S) state, (T, A) action and group fields (runs in a worker)."""
    with open_episode(Path(ctx.root), ref, ctx.contract) as episode:
        missing = [p.path for p in ctx.layout.state + ctx.layout.action if p.path not in episode.arrays]
        if missing:
            return {"id": ref.id, "skip": f"no {', '.join(missing)}"}
        frames = episode.arrays[ctx.layout.state[0].path].frames
        if frames < 2 * stage.MAX_SHIFT + 2:
            return {
                "id": ref.id,
                "skip": f"{frames} frames: too short for the probe (it needs {2 * stage.MAX_SHIFT + 2})",
            }
        try:
            state = concat(episode, ctx.layout.state, frames)
            action = concat(episode, ctx.layout.action, frames)
        except ValueError as exc:  # keys of unequal length or shape: F102/S102's business
            return {"id": ref.id, "skip": f"state and action do not line up ({exc})"}
        if not (np.isfinite(state).all() and np.isfinite(action).all()):
            return {"id": ref.id, "skip": "non-finite values (V101)"}
        meta = metadata_of(episode)
        groups = {k: str(meta[k]) for k in GROUP_FIELDS if meta.get(k) is not None}
        return {"id": ref.id, "state": state, "action": action, "groups": groups}


def _finding(code: str, key: str | None, message: str, episode: str | None = None) -> dict[str, Any]:
    """A finding of the registered rule; stage_report applies the contract's rules: and --select/--ignore."""
    from democli.checks import emit

    return emit(code, message, episode=episode, key=key)


def _splits(inp: Input) -> dict[str, str]:
    return version_splits(
        inp, "the probe trains on train and evaluates on val", "run democli split (and normalize) first"
    )


def _stats(inp: Input) -> dict[str, Any] | None:
    path = inp.root / "stats.json"
    if not has_sidecar(inp.root, "stats.json"):
        return None
    try:
        stats = json.loads(read_sidecar(inp.root, "stats.json"))
        return stats if isinstance(stats.get("features"), dict) else None
    except ValueError as exc:
        raise InputError(f"{path} is not JSON: {exc}", hint="rerun democli normalize") from None


def _select(refs: list[EpisodeRef], frames: dict[str, int], cap: int) -> tuple[list[EpisodeRef], bool]:
    """Every ref when their frames fit in ``cap``; else evenly spaced refs of each split in id order."""
    total = sum(frames.get(r.id, 0) for r in refs)
    if total <= cap or total == 0:
        return refs, False
    keep = max(2, int(len(refs) * cap / total))
    return [refs[i] for i in stage.every_nth(len(refs), keep)], True


def probe(
    input_path: Path,
    *,
    out: Path | None = None,
    contract: Path | None = None,
    epochs: int = 50,
    seed: int = 0,
    backend: str = "auto",
    max_frames: int = MAX_FRAMES,
    lag_tolerance: int = 0,
    new_contract: bool = False,
    input_format: str = "auto",
    run: RunOptions | None = None,
) -> ProbeResult:
    """Train the probe on input_path's train split, evaluate on val (docs/probe.md); with ``out``,
    write a version carrying reports/probe.json."""
    if epochs < 1:
        raise UsageError(f"--epochs must be at least 1, got {epochs}")
    if backend not in ("auto", "numpy", "torch"):
        raise UsageError(f"--backend must be auto, numpy or torch; got {backend!r}")
    if backend == "torch" and not stage.torch_available():
        raise UsageError("--backend torch: torch is not installed", hint="pip install torch, or use --backend numpy")
    if backend == "auto":
        backend = "torch" if stage.torch_available() else "numpy"
    run = run or RunOptions()
    inp, resolved = open_stage(
        "probe", input_path, out, contract=contract, new_contract=new_contract, run=run, input_format=input_format
    )
    assert resolved is not None  # contract_optional is off: no contract is a usage error
    c = resolved.contract
    layout = layout_of(c)
    if not layout.state or not layout.action:
        raise UsageError(
            f"the contract {c.name} has no low-dimensional state or no action to train on",
            hint="name them in the contract's export: block (state: [...], action: [...])",
        )
    splits = _splits(inp)
    frames = {e["id"]: int(e.get("frames") or 0) for e in inp.version["episodes"]}
    by_split: dict[str, list[EpisodeRef]] = {}
    for ref in sorted(inp.refs, key=lambda r: r.id):
        if splits.get(ref.id) in ("train", "val"):
            by_split.setdefault(splits[ref.id], []).append(ref)
    if not by_split.get("train") or not by_split.get("val"):
        raise UsageError(
            f"{inp.root / 'splits.json'} needs train and val episodes; it has "
            f"{len(by_split.get('train', []))} train and {len(by_split.get('val', []))} val"
        )
    total = sum(frames.get(r.id, 0) for refs in by_split.values() for r in refs)
    chosen, sampled = {}, False
    for name, refs in by_split.items():
        share = max(1, int(max_frames * sum(frames.get(r.id, 0) for r in refs) / max(total, 1)))
        chosen[name], cut = _select(refs, frames, share)
        sampled = sampled or cut
    refs = sorted(chosen["train"] + chosen["val"], key=lambda r: r.id)

    findings: list[dict[str, Any]] = []
    skipped: dict[str, str] = {}
    episodes: dict[str, list[dict[str, Any]]] = {"train": [], "val": []}
    ctx = ProbeContext(str(inp.root), layout, c)
    for r in run_map_ordered(episode_vectors, ctx, refs, run, failed):
        if r.get("error"):
            f = _finding("F106", None, f"reading the episode failed: {r['error']}; left out of the probe", r["id"])
            findings += [f] if f else []
        elif r.get("skip"):
            skipped[r["id"]] = r["skip"]
        else:
            episodes[splits[r["id"]]].append(r)
    if not episodes["train"] or not episodes["val"]:
        raise InputError(
            f"no readable train or val episode in {inp.root} to train the probe on",
            hint="democli validate names what is wrong with them",
        )
    stats = _stats(inp)
    cfg = stage.Config(epochs=epochs, seed=seed, backend=backend)
    result = _analyse(c, layout, episodes, stats, cfg, lag_tolerance)
    findings += result.pop("findings")
    result.update(
        {
            "democli": __version__,
            "backend": backend,
            "seed": seed,
            "episodes": {
                "train": len(episodes["train"]),
                "val": len(episodes["val"]),
                "skipped": dict(sorted(skipped.items())),
                "sampled": sampled,
                "max_frames": max_frames,
            },
        }
    )
    findings = sorted(findings, key=lambda f: (f["episode"] is not None, f["episode"] or "", f["code"], f["key"] or ""))
    report = stage_report("probe", c, len(refs), findings, run, probe=result)
    report["schema"] = 1
    res = ProbeResult(report, result)
    if out is not None:
        res.out = Path(out)
        episodes_m, files = same_episodes_plan(inp)
        sidecars: dict[str, Any] = dict(carried_sidecars(inp))
        sidecars["reports/probe.json"] = report
        options = {
            "epochs": epochs,
            "seed": seed,
            "backend": backend,
            "max_frames": max_frames,
            "lag_tolerance": lag_tolerance,
        }
        plan = VersionPlan(
            "probe", options, inp.version["name"], resolved, episodes_m, files, sidecars, parent_ref(inp, Path(out))
        )
        res.cleaned = write_version(Path(out), plan, run.force)
    return res


def _parts(layout_parts: Iterable[Any]) -> list[tuple[str, int]]:
    return [(p.path, p.stop - p.start) for p in layout_parts]


def _rounded(values: Iterable[Any], digits: int = 6) -> list[Any]:
    return [None if v is None or not np.isfinite(v) else round(float(v), digits) for v in values]


def _analyse(
    c: Contract,
    layout: Layout,
    episodes: dict[str, list[dict[str, Any]]],
    stats: dict[str, Any] | None,
    cfg: stage.Config,
    lag_tolerance: int,
) -> dict[str, Any]:
    train = [(e["state"], e["action"]) for e in episodes["train"]]
    val = [(e["state"], e["action"]) for e in episodes["val"]]
    findings: list[dict[str, Any] | None] = []
    # What the train split itself says, beside what stats.json recorded.
    s_all = np.concatenate([s for s, _ in train])
    a_all = np.concatenate([a for _, a in train])
    features = stats.get("features", {}) if stats else {}
    normalisation: dict[str, Any] = {
        "stats": "stats.json" if stats else "absent: train-split moments used",
        "mismatch": {},
    }
    if stats is not None and stats.get("episodes") == "all":
        findings.append(
            _finding(
                "P103",
                None,
                "stats.json was computed over every episode, not the train "
                "split: validation data leaks into the normalisation",
            )
        )
    for parts, arr in ((layout.state, s_all), (layout.action, a_all)):
        for p in parts:
            if p.path not in features:
                continue
            mean, std = stage.moments(arr[:, p.start : p.stop])
            bad = stage.stats_mismatch(features[p.path], p.path, mean, std)
            if bad:
                normalisation["mismatch"][p.path] = bad
                dims = ", ".join(str(b["dim"]) for b in bad[:8]) + (" …" if len(bad) > 8 else "")
                first = bad[0]
                findings.append(
                    _finding(
                        "P103",
                        p.path,
                        (
                            f"stats.json's mean/std of {p.path} differ from the train split's in dimension {dims} "
                            f"(dimension {first['dim']}: recorded {first['recorded'][0]:.4g}/{first['recorded'][1]:.4g}, "
                            f"train {first['train'][0]:.4g}/{first['train'][1]:.4g}); rerun democli normalize"
                        )
                        if first["dim"] is not None
                        else f"stats.json's {p.path} has {first['recorded'][0]} dimensions, the train split {first['train'][0]}",
                    )
                )
    if stats is not None:
        sx = stage.scaler_of(_parts(layout.state), features)
        sy = stage.scaler_of(_parts(layout.action), features)
    else:
        sx, sy = (
            stage.Scaler(m.astype(stage.DTYPE), np.maximum(sd_, stage.EPS).astype(stage.DTYPE))
            for m, sd_ in (stage.moments(s_all), stage.moments(a_all))
        )
    d_all = np.concatenate([np.diff(s, axis=0) for s, _ in train if len(s) > 1])
    sd = stage.Scaler(
        np.zeros(d_all.shape[1], stage.DTYPE), np.maximum(d_all.astype(np.float64).std(0), 1e-6).astype(stage.DTYPE)
    )
    identity = (
        stage.Scaler.identity(s_all.shape[1]),
        stage.Scaler.identity(s_all.shape[1]),
        stage.Scaler.identity(a_all.shape[1]),
    )

    def bc(eps: Episodes, scalers: Scalers, shift: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """BC inputs: the state and its change since the previous frame (an observation horizon of 2)."""
        fx, fd, fy = scalers
        x, y, owner = stage.rows(
            [(np.concatenate([fx(s[1:]), fd(np.diff(s, axis=0))], axis=1), fy(a[1:])) for s, a in eps], shift
        )
        return x, y, owner

    # The lag is judged on delta actions: the command at t is what moves the state from t to t+1.
    # An absolute target leads the measured state by the controller's tracking delay, which the
    # scan measures but cannot tell from a recording offset.
    judged = [p for p in layout.action if getattr(c.keys.get(p.path), "action_type", None) == "delta"]
    cols = np.concatenate([np.arange(p.start, p.stop) for p in (judged or layout.action)])

    def inverse(eps: Episodes, shift: int) -> tuple[np.ndarray, np.ndarray]:
        """Inverse-dynamics inputs: the state and its next change, against the action ``shift`` away."""
        x, y, _ = stage.rows(
            [(np.concatenate([sx(s[:-1]), sd(np.diff(s, axis=0))], axis=1), sy(a[:-1])[:, cols]) for s, a in eps], shift
        )
        return x, y

    x, y, _ = bc(train, (sx, sd, sy))
    xv, yv, owner_v = bc(val, (sx, sd, sy))
    if len(x) == 0 or len(xv) == 0:
        raise InputError(
            "the train or val episodes are too short for the probe "
            f"(it needs over {2 * stage.MAX_SHIFT + 2} frames per episode)"
        )
    with stage.one_blas_thread():
        w, train_curve, val_curve = stage.train(x, y, xv, yv, cfg, run=0)
        mean_y = y.astype(np.float64).mean(0)
        baseline = stage.mse(np.broadcast_to(mean_y, yv.shape), yv)
        verdict = stage.verdict(train_curve, val_curve, baseline)
        pred_v = stage.predict(w, xv) if verdict != "diverged" else np.full_like(yv, np.nan)
        r2 = stage.r2(pred_v, yv, mean_y) if verdict != "diverged" else [None] * yv.shape[1]
        # The same network on the raw values: what normalisation buys.
        xr, yr, _ = bc(train, identity)
        xrv, yrv, _ = bc(val, identity)
        _, raw_train, raw_val = stage.train(xr, yr, xrv, yrv, cfg, run=1)
        raw_baseline = stage.mse(np.broadcast_to(yr.astype(np.float64).mean(0), yrv.shape), yrv)
        raw_verdict = stage.verdict(raw_train, raw_val, raw_baseline)
        # Temporal alignment: an inverse-dynamics probe (closed-form ridge) at each shift.
        scan = {}
        for k in range(-stage.MAX_SHIFT, stage.MAX_SHIFT + 1):
            xs, ys = inverse(train, k)
            xsv, ysv = inverse(val, k)
            scan[k] = stage.ridge_loss(xs, ys, xsv, ysv)
        xs, ys = inverse(train, 0)
        xsv, ysv = inverse(val, 0)
        scan_baseline = stage.mse(np.broadcast_to(ys.astype(np.float64).mean(0), ysv.shape), ysv)
        lag = stage.best_shift(scan, scan_baseline, lag_tolerance)
        # Frame consistency: each group's mean residual against the other episodes'.
        all_eps = episodes["train"] + episodes["val"]
        xa, ya, owner = bc([(e["state"], e["action"]) for e in all_eps], (sx, sd, sy))
        offsets: list[dict[str, Any]] = []
        if verdict not in ("diverged", "no_better_than_baseline"):  # residuals of a policy that learnt
            resid = ya.astype(np.float64) - stage.predict(w, xa)
            per_episode = np.stack(
                [
                    resid[owner == i].mean(0) if (owner == i).any() else np.zeros(resid.shape[1])
                    for i in range(len(all_eps))
                ]
            )
            groups: dict[str, list[int]] = {}
            for i, e in enumerate(all_eps):
                for fld, value in sorted(e["groups"].items()):
                    groups.setdefault(f"metadata/{fld}={value}", []).append(i)
            offsets = stage.group_offsets(per_episode, groups)
            for g in offsets:
                g["source"] = "policy"
            # An observation key's level against what the other state keys predict (an end-effector
            # pose from the joints: forward kinematics), fitted on train in closed form.
            offsets += _observation_offsets(
                layout, [e["state"] for e in episodes["train"]], [e["state"] for e in all_eps], sx, groups, cfg
            )
    names = layout.action_names
    if verdict == "diverged":
        findings.append(
            _finding(
                "P102",
                None,
                f"training on normalised data diverged (train loss "
                f"{_fmt(train_curve[0])} -> {_fmt(train_curve[-1])}, best val "
                f"{_fmt(min(val_curve, default=float('nan')))}); check the "
                f"action normalisation and the units of each key",
            )
        )
    elif verdict == "no_better_than_baseline":
        findings.append(
            _finding(
                "P101",
                None,
                (
                    f"the policy's best val loss {min(val_curve):.4f} is no better than the mean action's {baseline:.4f}: "
                    f"the state does not predict the action (actions shuffled or misassigned across episodes?)"
                ),
            )
        )
    if lag and judged:
        way = "lag" if lag > 0 else "lead"
        findings.append(
            _finding(
                "T112",
                None,
                (
                    f"actions {way} observations by {abs(lag)} frame{'s' if abs(lag) != 1 else ''}: the inverse-dynamics "
                    f"probe's val loss is {scan[lag]:.4f} at shift {lag:+d} against {scan[0]:.4f} at 0"
                ),
            )
        )
    for g in offsets:
        who = f"{g['group'].split('/', 1)[1]} ({g['episodes']} episodes)"
        if g["source"] == "policy":
            dims = ", ".join(f"{names[d]} {o:+.2f}" for d, o in zip(g["dims"], g["offset"]))
            text = (
                f"{who}: the policy leaves a mean residual of {dims} (train stds) that no other episode "
                f"shares; check that group's calibration and frames"
            )
        else:
            dims = ", ".join(f"{g['names'][d]} {o:+.2f}" for d, o in zip(g["dims"], g["offset"]))
            text = (
                f"{who}: {g['source']} sits at {dims} (train stds) from what the other state keys predict, "
                f"unlike every other episode; check that group's calibration and frames"
            )
        findings.append(_finding("P104", g["group"], text))
    normalisation["unnormalised"] = {
        "train_loss": _rounded(raw_train),
        "val_loss": _rounded(raw_val),
        "baseline_val_loss": _rounded([raw_baseline])[0],
        "verdict": raw_verdict,
        "diverges_where_normalised_does_not": raw_verdict == "diverged" and verdict != "diverged",
    }
    return {
        "config": {
            "epochs": cfg.epochs,
            "hidden": [cfg.hidden, cfg.hidden],
            "batch": cfg.batch,
            "lr": cfg.lr,
            "inputs": "state and its change since the previous frame, normalised",
            "state": layout.state_names,
            "action": names,
        },
        "rows": {"train": int(len(x)), "val": int(len(xv))},
        "train_loss": _rounded(train_curve),
        "val_loss": _rounded(val_curve),
        "baseline_val_loss": _rounded([baseline])[0],
        "verdict": verdict,
        "r2": dict(zip(names, _rounded(r2, 4))),
        "alignment": {
            "val_loss_by_shift": {str(k): _rounded([v])[0] for k, v in scan.items()},
            "best_shift": lag,
            "baseline_val_loss": _rounded([scan_baseline])[0],
            "keys": [p.path for p in (judged or layout.action)],
            "judged": bool(judged),
            "note": None
            if judged
            else "no action key declares action_type: delta; the best shift "
            "is the absolute target's lead over the measured state "
            "(tracking delay), reported but not judged",
            "probe": "inverse dynamics (state, next state change) -> action, ridge",
            "tolerance": lag_tolerance,
        },
        "normalisation": normalisation,
        "groups": offsets,
        "findings": [f for f in findings if f is not None],
    }


def _observation_offsets(
    layout: Layout,
    train_states: list[np.ndarray],
    all_states: list[np.ndarray],
    sx: stage.Scaler,
    groups: dict[str, list[int]],
    cfg: stage.Config,
) -> list[dict[str, Any]]:
    """Groups whose level of one state key differs from what the other state keys predict."""
    out: list[dict[str, Any]] = []
    if len(layout.state) < 2:
        return out
    train = np.concatenate([sx(s) for s in train_states])
    idx = stage.every_nth(len(train), cfg.scan_frames)
    for part in layout.state:
        own = np.arange(part.start, part.stop)
        rest = np.setdiff1d(np.arange(train.shape[1]), own)
        fit = stage.ridge_fit(stage.random_features(train[idx][:, rest], cfg.seed), train[idx][:, own])
        per_episode = np.stack(
            [(sx(s)[:, own] - fit(stage.random_features(sx(s)[:, rest], cfg.seed))).mean(0) for s in all_states]
        )
        for g in stage.group_offsets(per_episode, groups):
            out.append({**g, "source": part.path, "names": list(part.names)})
    return out


def _fmt(v: float) -> str:
    return f"{v:.4g}" if np.isfinite(v) else "nan"
