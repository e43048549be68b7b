"""export: a version folder written as a training format, with splits, train statistics, an
episode map and a dataset card; atomically (a temporary folder beside OUT, renamed when complete).

The map (on the executor) reads each episode's clock, metadata and per-episode statistics;
the driver refuses an export whose clocks are off ``control_hz``, settles the order (train,
then val, then test, each by id) and the train statistics of every exported vector, then the
format's writer reads the episodes one at a time.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from democli import __version__
from democli.contract import Contract
from democli.errors import InputError, UsageError, read_json
from democli.exporters import (
    CODECS,
    EXPORTERS,
    ConsumerMissing,
    EpisodeInfo,
    Exporter,
    Job,
    Mismatch,
    exact_stats,
    get,
    names,
    not_carried,
    success_of,
    view,
)
from democli.exporters.source import source_facts
from democli.exporters import resize as resize_mod
from democli.exporters.vectors import Layout, clock_problem, downsample_factor, layout_of, read_frames
from democli.formats import open_episode
from democli.formats.episode import EpisodeRef
from democli.stages.export import IMAGE_STAT_FRAMES  # noqa: F401  (its public name here, as before)
from democli.pipeline import RunOptions, run_map, run_map_ordered
from democli.pipeline.links import outside_link_findings
from democli.checks import emit
from democli.pipeline import failed, open_stage, stage_report
from democli.version import AtomicFolder

SPLIT_ORDER = ("train", "val", "test")
EXPORT_MANIFEST = "export.json"
CARD_METADATA = (
    "task_id",
    "task_variant",
    "operator_id",
    "session_id",
    "success",
    "object_id",
    "environment_config",
    "failure_mode",
)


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
    not_carried: list[dict[str, str]] = field(default_factory=list)  # [{field, reason}], sorted


@dataclass(frozen=True)
class FactsContext:
    root: str
    contract: Any
    layout: Layout
    stats_for: frozenset[str]  # ids whose per-episode statistics the format stores
    partial_keys: tuple[Any, ...]  # (path, Feature) of keys stats.json lacks, measured on train episodes
    train: frozenset[str]
    stride: int = 1  # --fps: every stride-th frame is exported
    resize: tuple[Any, ...] = ()  # --image-size: (dataset path, resize.Placement) of each resized camera


def episode_facts(ctx: FactsContext, ref: EpisodeRef) -> dict[str, Any]:
    """One episode's clock, metadata and vector statistics (runs in a worker); its frames are read
    once, later, by the format's encoder (``stages.export``), which takes the image statistics."""
    from democli.stages import normalize as nstage

    lay = ctx.layout
    with open_episode(Path(ctx.root), ref, ctx.contract) as opened:
        episode = view(opened, ctx.stride, dict(ctx.resize))
        ts = np.asarray(episode.read("timestamps"), dtype=np.float64)
        problem = clock_problem(ts, lay.hz, lay.max_gap_periods)
        fr = read_frames(episode, lay)
        stats: dict[str, Any] = {}
        if fr.frames and ref.id in ctx.stats_for:
            stats["observation.state"] = exact_stats(fr.state)
            stats["action"] = exact_stats(fr.action)  # the cameras': in the encoding pass (stages/export.py)
        partials = {}
        if ref.id in ctx.train:
            for path, feature in ctx.partial_keys:
                if feature.kind == "vector":
                    partials[path] = nstage.vector_partial(feature, np.asarray(episode.read(path)))
                else:  # a resized camera: normalize's sample of frames, taken from the exported frames
                    partials[path] = nstage.image_partial(feature, episode, path, fr.frames)
        meta = {k: fr.metadata.get(k) for k in CARD_METADATA if k in fr.metadata}
        return {
            "id": ref.id,
            "frames": fr.frames,
            "clock": problem,
            "task": fr.task,
            "start": fr.start_time,
            "metadata": meta,
            "stats": stats,
            "partials": partials,
            "float64": [p.path for p in (*lay.state, *lay.action) if str(episode.arrays[p.path].dtype) == "float64"],
            "steps": sorted(fr.steps),
            "uncarried": _uncarried(opened),
        }


STRUCTURAL = ("steps/is_first", "steps/is_last")  # every format rebuilds these from the episode's bounds


def _uncarried(episode: Any) -> list[str]:
    """The source's arrays no contract key reads and no reader presents (an RLDS step's
    ``discount`` or ``language_embedding``): no export writes them, so the card names them."""
    inner = getattr(episode, "inner", episode)
    read = {src for src, _a, _b in getattr(episode, "_views", {}).values()}
    return sorted(set(getattr(inner, "hidden", {}) or {}) - read - set(STRUCTURAL))


def _read_json(path: Path, what: str) -> dict[str, Any] | None:
    if not path.is_file():
        return None
    doc: dict[str, Any] = read_json(
        path, message=f"{path} is not valid JSON", hint=f"re-run democli {what} to rewrite it"
    )
    return doc


def _concat_stats(parts: Sequence[Any], per_key: dict[str, dict[str, Any]]) -> dict[str, list[Any]]:
    """A vector's statistics from its keys' (count taken as the smallest)."""
    out: dict[str, list[Any]] = {}
    for stat in ("min", "max", "mean", "std", "q01", "q10", "q50", "q90", "q99"):
        vals: list[Any] = []
        for p in parts:
            vals.extend(np.ravel(per_key[p.path][stat]).tolist())
        out[stat] = vals
    out["count"] = [min(int(np.ravel(per_key[p.path]["count"])[0]) for p in parts)] if parts else [0]
    return out


def is_export(path: Path) -> bool:
    """A folder democli exported (``--force`` may replace it)."""
    return (Path(path) / EXPORT_MANIFEST).is_file()


MAX_REFUSED = 0.10  # share of the episodes export may leave out as off the clock before it fails the run


def export(
    input_path: Path,
    *,
    to: str,
    out: Path,
    split_layout: str = "single",
    video: bool = False,
    codec: str = "libsvtav1",
    chunk: int = 16,
    history: int = 2,
    verify: bool = False,
    contract: Path | None = None,
    new_contract: bool = False,
    input_format: str = "auto",
    strict: bool = False,
    max_refused: float = MAX_REFUSED,
    card_only: bool = False,
    fps: float | None = None,
    image_size: str | None = None,
    image_fit: str = "pad",
    run: RunOptions | None = None,
) -> ExportResult:
    """Write input_path as format ``to`` into ``out`` (DESIGN §6 export); see docs/export.md.

    An episode off the export clock is refused: left out, with its T finding in the export's
    report (exit 0, as every stage with -o); ``strict`` refuses the whole export instead, and
    so does a share of refused episodes over ``max_refused`` (exit 2: a run must not quietly
    export a fraction of what clean kept). ``card_only``: ``out`` is an existing export of
    input_path; only its card, load_dataset.py and notebook are written again (with the
    options it was exported with)."""
    from democli.exporters import card as card_mod
    from democli.exporters import package
    from democli.stages import normalize as nstage

    run = run or RunOptions()
    if to not in names():
        raise UsageError(f"--to must be one of {', '.join(names())}; got {to!r}")
    exporter = get(to)
    prior = _prior_export(Path(out), to) if card_only else None
    if prior is not None:
        opts = prior.get("options") or {}
        split_layout, video = opts.get("split_layout", split_layout), bool(opts.get("video", video))
        codec, chunk, history = opts.get("codec") or codec, opts.get("chunk", chunk), opts.get("history", history)
        fps = opts.get("fps", fps)
        image_size = opts.get("image_size", image_size)
        image_fit = opts.get("image_fit") or image_fit
    if split_layout not in ("single", "separate"):
        raise UsageError(f"--split-layout must be single or separate; got {split_layout!r}")
    if codec not in CODECS:
        raise UsageError(f"--codec must be one of {', '.join(CODECS)}; got {codec!r}")
    if video and not exporter.video:
        raise UsageError(f"--video is not supported by --to {to}: it stores frames as images", hint="drop --video")
    if chunk < 1 or history < 1:
        raise UsageError("--chunk and --history must be at least 1")
    try:
        size = None if image_size is None else resize_mod.parse_size(image_size)
        resize_mod.place((1, 1), (1, 1), image_fit)
    except ValueError as exc:
        raise UsageError(
            str(exc), hint=f"--image-fit is one of {', '.join(resize_mod.FITS)} (docs/export.md)"
        ) from None
    if verify and exporter.missing():
        raise UsageError(
            f"--verify loads the export with {exporter.consumer}, and {exporter.missing()} is not installed here",
            hint=f"install it with {exporter.install}, or drop --verify",
        )
    inp, resolved = open_stage(
        "export",
        input_path,
        out,
        contract=contract,
        new_contract=new_contract,
        run=run,
        input_format=input_format,
        version_needed=False,
    )
    c = resolved.contract
    layout = layout_of(c)
    try:
        stride = downsample_factor(float(c.control_hz), fps)
    except ValueError as exc:
        raise UsageError(
            str(exc), hint="export --fps takes every k-th frame; resample to another rate is not done here"
        ) from None
    if stride > 1:
        from dataclasses import replace

        layout = replace(layout, hz=float(c.control_hz) / stride)
    placements = resize_mod.plans(layout, size, image_fit)
    layout = resize_mod.resized_layout(layout, size)
    if not layout.state and not layout.action:
        raise UsageError(
            f"the contract {c.name} exports no state and no action keys",
            hint="name them in the contract's export: block (state: [...], action: [...])",
        )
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
    if stride > 1:  # stats.json describes every frame; the vectors' statistics are computed on what is exported
        have = {p: v for p, v in have.items() if p in {path for path, _cam in layout.images}}
    have = {p: v for p, v in have.items() if p not in placements}  # a resized camera's are measured here
    missing: list[Any] = []
    first_train = next(r for r in refs if r.id in train)
    with open_episode(inp.root, first_train, c) as opened0:
        ep0 = view(opened0, stride, placements)
        left_out = source_keys_left_out(ep0, layout, c)
        for path, _cam in layout.images:
            if path in placements and path in ep0.arrays:
                channels = ep0.arrays[path].shape[3] if len(ep0.arrays[path].shape) > 3 else 1
                missing.append((path, nstage.plan_feature(path, "image", "none", None, None, channels)))
        for part in (*layout.state, *layout.action):
            if part.path not in have and part.path in ep0.arrays:
                spec = c.keys[part.path]
                missing.append(
                    (
                        part.path,
                        nstage.plan_feature(
                            part.path,
                            "vector",
                            "none",
                            spec.range,
                            np.asarray(ep0.read(part.path)),
                            part.stop - part.start,
                        ),
                    )
                )
    ctx = FactsContext(
        str(inp.root),
        c,
        layout,
        frozenset(r.id for r in refs),
        tuple(missing),
        train,
        stride,
        tuple(sorted(placements.items())),
    )
    facts = run_map(episode_facts, ctx, refs, run, failed)
    by_id = {f["id"]: f for f in facts}
    broken = [f for f in facts if f.get("error")]
    if broken:
        f = broken[0]
        raise InputError(
            f"episode {f['id']} cannot be read: {f['error']}",
            hint="validate and clean the version first; export needs every episode readable",
        )
    off = [(r.id, by_id[r.id]["clock"]) for r in refs if by_id[r.id]["clock"]]
    if not 0 <= max_refused <= 1:
        raise UsageError(f"--max-refused must be a share from 0 to 1, got {max_refused:g}")
    if off and (strict or len(off) > max_refused * len(refs)):
        lines = "; ".join(f"{i}: {p['code']} {p['message']}" for i, p in off[:5])
        more = f" (and {len(off) - 5} more)" if len(off) > 5 else ""
        share = "" if strict else (f" ({len(off)} of {len(refs)}, over the --max-refused share {max_refused:g})")
        fixes = sorted({p["repair"] for _i, p in off if p.get("repair")})
        raise InputError(
            f"{len(off)} episode(s) are off the {layout.hz:g} Hz export clock{share}: {lines}{more}",
            hint=(
                f"repair them with democli clean --repair {','.join(fixes)}"
                if fixes
                else "drop them with democli clean"
            )
            + " before exporting",
        )
    refused = [emit(p["code"], f"refused from the export: {p['message']}", episode=i, key="timestamps") for i, p in off]
    refs = [r for r in refs if not by_id[r.id]["clock"]]
    # A raw folder's links out of it were left out by open_input; the report says so (no paths: it is in OUT).
    checked = len(refs) + len(refused) + len(inp.outside_links)
    refused = sorted(refused + outside_link_findings(inp, None), key=lambda f: f["episode"])
    if not any(r.id in train for r in refs):
        raise UsageError(
            f"{input_path}: every train episode is off the {layout.hz:g} Hz export clock",
            hint="repair them with democli clean --repair resample (or retime, as their T finding says)",
        )
    # Train statistics of each exported feature: stats.json's where it has the key, else measured here.
    per_key: dict[str, dict[str, Any]] = {p: dict(have[p]) for p in have}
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
    stats: dict[str, dict[str, Any]] = {}
    for name, parts in (("observation.state", layout.state), ("action", layout.action)):
        if parts and all(p.path in per_key for p in parts):
            stats[name] = _concat_stats(parts, per_key)
    for path, cam in layout.images:
        if path in per_key:
            stats[f"observation.images.{cam}"] = {k: v for k, v in per_key[path].items() if k != "policy"}
    infos = [
        EpisodeInfo(
            r.id,
            split_of[r.id],
            by_id[r.id]["frames"],
            by_id[r.id]["task"],
            by_id[r.id]["start"],
            by_id[r.id]["metadata"],
            by_id[r.id]["stats"],
            tuple(by_id[r.id].get("steps", ())),
        )
        for r in refs
    ]
    job = Job(
        inp.root,
        c,
        layout,
        inp.version["name"] if inp.manifest else Path(input_path).name,
        infos,
        {r.id: r for r in refs},
        stats,
        video=video,
        codec=codec,
        chunk=chunk,
        history=history,
        stride=stride,
        resize=placements,
    )
    job.mapper = lambda fn, context, items: run_map_ordered(fn, context, items, run, _encode_failed)
    facts_of_source = source_facts(inp.root, refs)
    job.extra.update(source=facts_of_source, robot_type=robot_type(c, facts_of_source))
    job.extra["uncarried"] = sorted({name for f in facts for name in f.get("uncarried", [])})
    dropped = not_carried(
        [*left_out, *(exporter.drops(job) if exporter.drops else ()), *common_drops(job, facts_of_source)]
    )
    float64 = sorted({p for f in facts for p in f.get("float64", [])})
    source_hash = None
    if inp.manifest is not None:
        from democli.version import MANIFEST, sha256_file

        source_hash = sha256_file(inp.root / MANIFEST)
    provenance = {
        "democli": __version__,
        "format": to,
        "source": {"name": job.name, "manifest_sha256": source_hash, "contract": c.info()},
        "options": {
            "split_layout": split_layout,
            "video": video,
            "codec": codec if video else None,
            "chunk": chunk,
            "history": history,
            "fps": fps,
            "image_size": image_size,
            "image_fit": image_fit if size is not None else None,
        },
        "rate": {
            "control_hz": float(c.control_hz),
            "fps": layout.hz,
            "every": stride,
            "frames": "0, k, 2k, ... of each episode (k = every)",
        },
        "image_size": None
        if size is None
        else {
            "size": list(size),
            "fit": image_fit,
            "method": "area average (docs/export.md)",
            "cameras": {
                cam: (placements[path].info() if path in placements else "already this size: not resized")
                for path, cam in layout.images
            },
        },
        "stats": {"from_stats_json": sorted(p for p in have), "computed_by_export": sorted(computed)},
        "float64_narrowed": float64,
        "not_carried": dropped,
        "stats_cover": {"split": "train", "episodes": sum(1 for i in infos if i.split == "train")},
    }
    total_frames = sum(i.frames for i in infos)
    report = stage_report(
        "export",
        c,
        checked,
        refused,
        run,
        export={
            "format": to,
            "episodes": len(refs),
            "frames": total_frames,
            "splits": {s: sum(1 for i in infos if i.split == s) for s in SPLIT_ORDER},
        },
    )
    report["not_carried"] = dropped
    report["verified"] = None
    report["export"]["image_size"] = provenance["image_size"]  # --image-size: per camera, from / to / fit
    if exporter.split_folders:
        split_layout = "single"
    groups = (
        [(None, infos)]
        if split_layout == "single"
        else [(s, [i for i in infos if i.split == s]) for s in SPLIT_ORDER if any(i.split == s for i in infos)]
    )
    if prior is not None:
        return _rewrite_card(Path(out), prior, job, exporter, groups, infos, split_layout, source_hash)
    episode_map: dict[str, Any] = {}
    text = ""
    output = AtomicFolder(Path(out), force=run.force, replaceable=is_export, kind="export")
    verified = None
    with output:
        tmp = output.root
        written = []
        for split, eps in groups:
            root = tmp if split is None else tmp / split
            places = exporter.write(job, root, eps)
            emap: dict[str, Any] = {"format": to, "episodes": {k: places[k] for k in sorted(places)}}
            output.write_document("episode_map.json" if split is None else f"{split}/episode_map.json", emap)
            written.append((split, eps, root))
            episode_map.update(emap["episodes"])
        if job.extra.get("video_copy"):  # LeRobot --video: per camera, "stream copy" or why it was re-encoded
            provenance["video_copy"] = report["export"]["video_copy"] = dict(sorted(job.extra["video_copy"].items()))
        if verify:  # before the card and the report, so both say what was verified
            # the check reads the source as this export did (--fps, --image-size): from export.json,
            # written now and again below with the verification in it
            output.write_document(EXPORT_MANIFEST, provenance)
            verified = run_verify(to, tmp, Path(input_path))
            provenance["verified"] = report["verified"] = verified
        for split, eps, _root in written:
            text = card_mod.render(job, exporter, eps, provenance, split, report)
            for rel, data in (
                ("README.md", text),
                (EXPORT_MANIFEST, provenance),
                ("splits.json", splits_doc or {"episodes": split_of, "note": "no splits.json: all train"}),
                ("stats.json", stats_doc or {"features": {}, "note": "no stats.json in the source"}),
                ("export_stats.json", stats),
                *package.files(job, to).items(),
            ):
                output.write_document(rel if split is None else f"{split}/{rel}", data)
        if split_layout == "separate":
            text = card_mod.render(job, exporter, infos, provenance, None, report)
            output.write_document("README.md", text)
            output.write_document(EXPORT_MANIFEST, provenance)
            output.write_document("episode_map.json", {"format": to, "episodes": dict(sorted(episode_map.items()))})
        output.write_document("reports/export.json", report)
        output.commit()
    return ExportResult(
        report,
        Path(out),
        to,
        len(refs),
        total_frames,
        card=text,
        episode_map=episode_map,
        verify=verified,
        not_carried=dropped,
    )


def _encode_failed(item: Any, failure: Any) -> dict[str, Any]:
    """An encoding worker's failure, as the runner's failed result of the episode (item: (ref, task))."""
    return failed(item[0], failure)


def source_keys_left_out(episode: Any, layout: Layout, contract: Contract) -> list[dict[str, str]]:
    """The source's observation and action keys (cameras included) no exported vector or image holds."""
    exported = {p.path for p in (*layout.state, *layout.action)} | {path for path, _cam in layout.images}
    out = []
    for path, info in sorted(episode.arrays.items()):
        if path.split("/", 1)[0] not in ("observations", "actions") or path in exported:
            continue
        camera = len(info.frame_shape) >= 2 and info.dtype in ("uint8", "uint16")
        what = "a camera" if camera else "a key"
        why = (
            "the contract does not declare it"
            if path not in contract.keys
            else "the contract's export: block does not name it"
        )
        out.append({"field": path, "reason": f"{what} of the source that {why}"})
    return out


def robot_type(contract: Contract, facts: Any) -> str | None:
    """The contract's robot.platform, else what the source declares; None when neither says."""
    platform = (contract.robot or {}).get("platform")
    if platform and str(platform).lower() != "unknown":
        return str(platform)
    return None if facts.robot_type is None else str(facts.robot_type)


def common_drops(job: Job, facts: Any) -> list[dict[str, str]]:
    out = []
    if job.extra.get("robot_type") is None:
        out.append(
            {
                "field": "robot_type",
                "reason": "neither the contract's robot.platform nor the source declares it: written as unknown",
            }
        )
    known = [e for e in job.episodes if success_of(job.root, e.id, e.metadata) is not None]
    if len(known) < len(job.episodes) and job.episodes:
        out.append(
            {
                "field": "success",
                "reason": f"unknown for {len(job.episodes) - len(known)} of "
                f"{len(job.episodes)} episodes (no label in the source); "
                "see docs/export.md for how each format says unknown",
            }
        )
    for name in job.extra.get("uncarried", ()):
        out.append(
            {
                "field": name,
                "reason": "a field of the source no contract key reads: name it with source: to carry it",
            }
        )
    from democli.formats.lerobot import canonical_name

    carried = set()
    for path, _cam in job.layout.images:
        carried |= {path, job.contract.keys[path].source}
    for cam in facts.cameras:
        if canonical_name(cam) not in carried and cam not in carried:
            out.append(
                {
                    "field": cam,
                    "reason": "a camera the source declares that this export does not carry "
                    "(its frames are absent, or the contract leaves it out)",
                }
            )
    return out


def _prior_export(out: Path, to: str) -> dict[str, Any]:
    """OUT's export.json, for --card-only: OUT must be a democli export in format ``to``."""
    doc = _read_json(out / EXPORT_MANIFEST, "export")
    if doc is None:
        raise InputError(
            f"{out} is not a democli export (no {EXPORT_MANIFEST})",
            hint="--card-only rewrites the card of an existing export; export without it first",
        )
    if doc.get("format") != to:
        raise UsageError(f"{out} is an export to {doc.get('format')}, not {to}", hint=f"pass --to {doc.get('format')}")
    return doc


def _rewrite_card(
    out: Path,
    prior: dict[str, Any],
    job: Job,
    exporter: Exporter,
    groups: Sequence[tuple[str | None, list[Any]]],
    infos: list[Any],
    split_layout: str,
    source_hash: str | None,
) -> ExportResult:
    """--card-only: README.md, load_dataset.py and the notebook of each dataset root, each replaced
    atomically under OUT's lock; nothing else in OUT changes."""
    from democli.exporters import card as card_mod
    from democli.exporters import package
    from democli.version import OutputLock, tmp_write

    if (prior.get("source") or {}).get("manifest_sha256") != source_hash:
        raise InputError(
            f"{out} was exported from another version than {job.root} (its dataset.json differs)",
            hint="pass the version it was exported from, or export again without --card-only",
        )
    roots = [(out if split is None else out / split, split, eps) for split, eps in groups]
    for root, _split, eps in roots:
        have = set(((_read_json(root / "episode_map.json", "export") or {}).get("episodes") or {}))
        if have != {e.id for e in eps}:
            raise InputError(
                f"{root / 'episode_map.json'} lists other episodes than {job.root} exports now",
                hint="export again without --card-only",
            )
    report = _read_json(out / "reports" / EXPORT_MANIFEST, "export") or {}
    lock = OutputLock(Path(os.path.abspath(out)), shown=out)
    lock.acquire()
    try:
        text = ""
        for root, split, eps in roots:
            text = card_mod.render(job, exporter, eps, prior, split, report)
            for rel, data in (("README.md", text), *package.files(job, exporter.name).items()):
                tmp_write(root / rel, data.encode("utf-8"))
        if split_layout == "separate":
            text = card_mod.render(job, exporter, infos, prior, None, report)
            tmp_write(out / "README.md", text.encode("utf-8"))
    finally:
        lock.release()
    return ExportResult(report, out, exporter.name, len(infos), sum(i.frames for i in infos), card=text)


def run_verify(to: str, out: Path, source: Path) -> dict[str, Any]:
    """Load ``out`` with the format's real consumer and compare every value; what was checked, by which
    consumer and version (reports/export.json ``verified``). A missing consumer is refused before writing."""
    exporter = EXPORTERS[to]
    base = {"consumer": exporter.consumer, "version": exporter.consumer_version(), "checks": list(exporter.checks)}
    if exporter.verify is None:
        raise UsageError(f"--verify: the {to} export has no consumer check", hint="drop --verify")
    try:
        checked = exporter.verify(out, source)
    except ConsumerMissing as exc:  # importable at the start, gone since: still no verification
        raise UsageError(str(exc), hint=f"install it with {exporter.install}, or drop --verify") from None
    except Mismatch as exc:
        return {
            **base,
            "status": "mismatch",
            "message": str(exc),
            "key": exc.key,
            "episode": exc.episode,
            "frame": exc.frame,
        }
    if not exporter.consumer_verified:
        return {
            **base,
            "status": "layout-checked",
            **checked,
            "message": f"{exporter.consumer} is not on a package registry: its loader's expectations were "
            "checked value by value, not the loader itself",
        }
    return {**base, "status": "ok", **checked}
