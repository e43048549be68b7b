"""export: a version folder written as a training format, with splits, train statistics, an
episode map and a dataset card; atomically (a temporary folder beside OUT, renamed when complete).

The map (on the executor) reads each episode's clock, metadata and per-episode statistics;
the driver refuses an export whose clocks are off ``control_hz``, settles the order (train,
then val, then test, each by id) and the train statistics of every exported vector, then the
format's writer reads the episodes one at a time.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from democli import __version__
from democli.errors import InputError, UsageError, read_json
from democli.exporters import (
    CODECS,
    EXPORTERS,
    ConsumerMissing,
    EpisodeInfo,
    Job,
    Mismatch,
    exact_stats,
    get,
    image_stats,
    names,
)
from democli.exporters.vectors import Layout, clock_problem, layout_of, read_frames
from democli.formats import open_episode
from democli.formats.episode import EpisodeRef
from democli.pipeline import RunOptions, run_map
from democli.pipeline.links import outside_link_findings
from democli.checks import emit
from democli.pipeline import failed, open_stage, stage_report
from democli.version import AtomicFolder

SPLIT_ORDER = ("train", "val", "test")
IMAGE_STAT_FRAMES = 8       # per-episode image statistics, as normalize samples them
EXPORT_MANIFEST = "export.json"
CARD_METADATA = ("task_id", "task_variant", "operator_id", "session_id", "success", "object_id",
                 "environment_config", "failure_mode")


@dataclass
class ExportResult:
    report: dict[str, Any]
    out: Path
    format: str
    episodes: int
    frames: int
    verify: dict[str, Any] | None = None
    card: str = ""
    episode_map: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class FactsContext:
    root: str
    contract: Any
    layout: Layout
    stats_for: frozenset          # ids whose per-episode statistics the format stores
    partial_keys: tuple           # (path, Feature) of keys stats.json lacks, measured on train episodes
    train: frozenset


def episode_facts(ctx: FactsContext, ref: EpisodeRef) -> dict[str, Any]:
    """One episode's clock, metadata and statistics (runs in a worker)."""
    from democli.stages import normalize as nstage

    lay = ctx.layout
    with open_episode(Path(ctx.root), ref, ctx.contract) as episode:
        ts = np.asarray(episode.read("timestamps"), dtype=np.float64)
        problem = clock_problem(ts, lay.hz, lay.max_gap_periods)
        fr = read_frames(episode, lay)
        stats: dict[str, Any] = {}
        if fr.frames and ref.id in ctx.stats_for:
            stats["observation.state"] = exact_stats(fr.state)
            stats["action"] = exact_stats(fr.action)
            picks = np.unique(np.linspace(0, fr.frames - 1, IMAGE_STAT_FRAMES).round().astype(int))
            for path, cam in lay.images:
                frames = np.stack([episode.read_slice(path, int(i), int(i) + 1)[0] for i in picks])
                stats[f"observation.images.{cam}"] = image_stats(frames)
        partials = {}
        if ref.id in ctx.train:
            for path, feature in ctx.partial_keys:
                partials[path] = nstage.vector_partial(feature, np.asarray(episode.read(path)))
        meta = {k: fr.metadata.get(k) for k in CARD_METADATA if k in fr.metadata}
        return {"id": ref.id, "frames": fr.frames, "clock": problem, "task": fr.task,
                "start": fr.start_time, "metadata": meta, "stats": stats, "partials": partials,
                "float64": [p.path for p in (*lay.state, *lay.action)
                            if str(episode.arrays[p.path].dtype) == "float64"]}


def _read_json(path: Path, what: str) -> dict | None:
    if not path.is_file():
        return None
    return read_json(path, message=f"{path} is not valid JSON", hint=f"re-run democli {what} to rewrite it")


def _concat_stats(parts, per_key: dict[str, dict]) -> dict[str, list]:
    """A vector's statistics from its keys' (count taken as the smallest)."""
    out: dict[str, list] = {}
    for stat in ("min", "max", "mean", "std", "q01", "q10", "q50", "q90", "q99"):
        vals: list = []
        for p in parts:
            vals.extend(np.ravel(per_key[p.path][stat]).tolist())
        out[stat] = vals
    out["count"] = [min(int(np.ravel(per_key[p.path]["count"])[0]) for p in parts)] if parts else [0]
    return out


def is_export(path: Path) -> bool:
    """A folder democli exported (``--force`` may replace it)."""
    return (Path(path) / EXPORT_MANIFEST).is_file()


def export(input_path: Path, *, to: str, out: Path, split_layout: str = "single", video: bool = False,
           codec: str = "libsvtav1", chunk: int = 16, history: int = 2, verify: bool = False,
           contract: Path | None = None, new_contract: bool = False, input_format: str = "auto",
           strict: bool = False, run: RunOptions | None = None) -> ExportResult:
    """Write input_path as format ``to`` into ``out`` (DESIGN §6 export); see docs/export.md.

    An episode off the export clock is refused: left out, with its T finding in the export's
    report (exit 0, as every stage with -o); ``strict`` refuses the whole export instead."""
    from democli.exporters import card as card_mod
    from democli.stages import normalize as nstage

    run = run or RunOptions()
    if to not in names():
        raise UsageError(f"--to must be one of {', '.join(names())}; got {to!r}")
    exporter = get(to)
    if split_layout not in ("single", "separate"):
        raise UsageError(f"--split-layout must be single or separate; got {split_layout!r}")
    if codec not in CODECS:
        raise UsageError(f"--codec must be one of {', '.join(CODECS)}; got {codec!r}")
    if video and not exporter.video:
        raise UsageError(f"--video is not supported by --to {to}: it stores frames as images",
                         hint="drop --video")
    if chunk < 1 or history < 1:
        raise UsageError("--chunk and --history must be at least 1")
    inp, resolved = open_stage("export", input_path, out, contract=contract, new_contract=new_contract, run=run,
                               input_format=input_format, version_needed=False)
    c = resolved.contract
    layout = layout_of(c)
    if not layout.state and not layout.action:
        raise UsageError(f"the contract {c.name} exports no state and no action keys",
                         hint="name them in the contract's export: block (state: [...], action: [...])")
    splits_doc = _read_json(inp.root / "splits.json", "split") if inp.manifest is not None else None
    stats_doc = _read_json(inp.root / "stats.json", "normalize") if inp.manifest is not None else None
    assigned = (splits_doc or {}).get("episodes") or {}
    split_of = {ref.id: (assigned.get(ref.id, "train") if splits_doc else "train") for ref in inp.refs}
    unknown = sorted({s for s in split_of.values() if s not in SPLIT_ORDER})
    if unknown:
        raise InputError(f"{inp.root / 'splits.json'} names splits {unknown}; export knows train, val, test")
    refs = sorted(inp.refs, key=lambda r: (SPLIT_ORDER.index(split_of[r.id]), r.id))
    if not refs:
        raise InputError(f"{input_path}: no episodes to export")
    train = frozenset(i for i, s in split_of.items() if s == "train")
    if not train:
        raise UsageError(f"{input_path}: no episode is in train; the export's statistics come from train")

    have = (stats_doc or {}).get("features") or {}
    missing: list = []
    first_train = next(r for r in refs if r.id in train)
    with open_episode(inp.root, first_train, c) as ep0:
        for part in (*layout.state, *layout.action):
            if part.path not in have and part.path in ep0.arrays:
                spec = c.keys[part.path]
                missing.append((part.path, nstage.plan_feature(
                    part.path, "vector", "none", spec.range, np.asarray(ep0.read(part.path)),
                    part.stop - part.start)))
    ctx = FactsContext(str(inp.root), c, layout, frozenset(r.id for r in refs), tuple(missing), train)
    facts = run_map(episode_facts, ctx, refs, run, failed)
    by_id = {f["id"]: f for f in facts}
    broken = [f for f in facts if f.get("error")]
    if broken:
        f = broken[0]
        raise InputError(f"episode {f['id']} cannot be read: {f['error']}",
                         hint="validate and clean the version first; export needs every episode readable")
    off = [(r.id, by_id[r.id]["clock"]) for r in refs if by_id[r.id]["clock"]]
    if off and strict:
        lines = "; ".join(f"{i}: {p['code']} {p['message']}" for i, p in off[:5])
        more = f" (and {len(off) - 5} more)" if len(off) > 5 else ""
        raise InputError(f"{len(off)} episode(s) are off the {layout.hz:g} Hz export clock: {lines}{more}",
                         hint="resample them with democli clean --repair resample, or drop them "
                              "(democli clean) before exporting")
    refused = [emit(p["code"], f"refused from the export: {p['message']}", episode=i, key="timestamps")
               for i, p in off]
    refs = [r for r in refs if not by_id[r.id]["clock"]]
    # A raw folder's links out of it were left out by open_input; the report says so (no paths: it is in OUT).
    checked = len(refs) + len(refused) + len(inp.outside_links)
    refused = sorted(refused + outside_link_findings(inp, None), key=lambda f: f["episode"])
    if not any(r.id in train for r in refs):
        raise UsageError(f"{input_path}: every train episode is off the {layout.hz:g} Hz export clock",
                         hint="resample them with democli clean --repair resample")
    # Train statistics of each exported feature: stats.json's where it has the key, else measured here.
    per_key: dict[str, dict] = {p: dict(have[p]) for p in have}
    computed = []
    for path, feature in missing:
        acc = nstage.Accumulator(feature)
        for r in refs:
            if r.id in train:
                acc.add(by_id[r.id]["partials"].get(path))
        res = acc.result()
        if res is not None:
            per_key[path] = res
            computed.append(path)
    stats: dict[str, dict] = {}
    for name, parts in (("observation.state", layout.state), ("action", layout.action)):
        if parts and all(p.path in per_key for p in parts):
            stats[name] = _concat_stats(parts, per_key)
    for path, cam in layout.images:
        if path in per_key:
            stats[f"observation.images.{cam}"] = {k: v for k, v in per_key[path].items() if k != "policy"}
    infos = [EpisodeInfo(r.id, split_of[r.id], by_id[r.id]["frames"], by_id[r.id]["task"], by_id[r.id]["start"],
                         by_id[r.id]["metadata"], by_id[r.id]["stats"]) for r in refs]
    job = Job(inp.root, c, layout, inp.manifest["name"] if inp.manifest else Path(input_path).name, infos,
              {r.id: r for r in refs}, stats, video=video, codec=codec, chunk=chunk, history=history)
    float64 = sorted({p for f in facts for p in f.get("float64", [])})
    source_hash = None
    if inp.manifest is not None:
        from democli.version import MANIFEST, sha256_file

        source_hash = sha256_file(inp.root / MANIFEST)
    provenance = {"democli": __version__, "format": to, "source": {"name": job.name, "manifest_sha256": source_hash,
                                                                    "contract": c.info()},
                  "options": {"split_layout": split_layout, "video": video, "codec": codec if video else None,
                              "chunk": chunk, "history": history},
                  "stats": {"from_stats_json": sorted(p for p in have), "computed_by_export": sorted(computed)},
                  "float64_narrowed": float64}
    total_frames = sum(i.frames for i in infos)
    report = stage_report("export", c, checked, refused, run,
                          export={"format": to, "episodes": len(refs), "frames": total_frames,
                                  "splits": {s: sum(1 for i in infos if i.split == s) for s in SPLIT_ORDER}})
    if exporter.split_folders:
        split_layout = "single"
    groups = [(None, infos)] if split_layout == "single" else \
        [(s, [i for i in infos if i.split == s]) for s in SPLIT_ORDER if any(i.split == s for i in infos)]
    episode_map: dict[str, Any] = {}
    text = ""
    output = AtomicFolder(Path(out), force=run.force, replaceable=is_export, kind="export")
    with output:
        tmp = output.root
        for split, eps in groups:
            root = tmp if split is None else tmp / split
            places = exporter.write(job, root, eps)
            emap = {"format": to, "episodes": {k: places[k] for k in sorted(places)}}
            text = card_mod.render(job, exporter, eps, provenance, split)
            for rel, data in (("episode_map.json", emap), ("README.md", text), (EXPORT_MANIFEST, provenance),
                              ("splits.json", splits_doc or {"episodes": split_of, "note": "no splits.json: all train"}),
                              ("stats.json", stats_doc or {"features": {}, "note": "no stats.json in the source"}),
                              ("export_stats.json", stats)):
                output.write_document(rel if split is None else f"{split}/{rel}", data)
            episode_map.update(emap["episodes"])
        if split_layout == "separate":
            text = card_mod.render(job, exporter, infos, provenance, None)
            output.write_document("README.md", text)
            output.write_document(EXPORT_MANIFEST, provenance)
            output.write_document("episode_map.json",
                                  {"format": to, "episodes": dict(sorted(episode_map.items()))})
        output.write_document("reports/export.json", report)
        output.commit()
    result = ExportResult(report, Path(out), to, len(refs), total_frames, card=text, episode_map=episode_map)
    if verify:
        result.verify = run_verify(to, Path(out), Path(input_path))
        report["export"]["verify"] = result.verify
    return result


def run_verify(to: str, out: Path, source: Path) -> dict[str, Any]:
    """Load ``out`` with the format's real consumer when importable; say which extra gives it otherwise."""
    exporter = EXPORTERS[to]
    try:
        checked = exporter.verify(out, source)
    except ConsumerMissing as exc:
        return {"consumer": exporter.consumer, "status": "not-installed", "message": str(exc)}
    except Mismatch as exc:
        return {"consumer": exporter.consumer, "status": "mismatch", "message": str(exc),
                "key": exc.key, "episode": exc.episode, "frame": exc.frame}
    if not exporter.consumer_verified:
        return {"consumer": exporter.consumer, "status": "layout-checked", **checked,
                "message": f"{exporter.consumer} is not on a package registry: its loader's expectations were "
                           "checked value by value, not the loader itself"}
    return {"consumer": exporter.consumer, "status": "ok", **checked}
