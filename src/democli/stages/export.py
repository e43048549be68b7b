"""export on the Stage protocol (``ExportStage``) and its per-episode work, run in the workers: the
facts map (``episode_facts``: each episode's clock, metadata and vector statistics), then the
encode pass: one episode opened once through the export's view
(``--fps``, ``--image-size``), its frames encoded as the format stores them (a LeRobot episode's PNG
images and parquet table, an RLDS episode's TFRecord record, an ACT episode's HDF5 file) and its
per-episode image statistics taken in the same pass, from the frames it encodes.

The stage's write (through the format's writer) sends one ``EncodeTask`` per episode through the
runner's ordered map (``setup.map``) and writes what comes back in episode order, so
the bytes written do not depend on how many workers encoded them.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Iterable, Sequence

import numpy as np

from democli.contract import Contract
from democli.errors import InputError, UsageError, read_json
from democli.formats.episode import EpisodeRef
from democli.stages.base import Outcome, Result, Setup, Stage, outside_link_findings

if TYPE_CHECKING:
    from democli.exporters import Exporter, Job
    from democli.exporters.vectors import Layout

IMAGE_STAT_FRAMES = 8  # per-episode image statistics, as normalize samples them


@dataclass(frozen=True)
class EncodeContext:
    """What every worker gets once: the input's root (the runner checks links against it), the
    export's job (without its driver-side mapper) and the format whose encoder runs."""

    root: str
    job: Any  # democli.exporters.Job
    format: str


@dataclass(frozen=True)
class EncodeTask:
    """One episode to encode: its export index, what the map learned of it, and the writer's
    per-episode settings (first row, task index, file to write, ...)."""

    index: int
    info: Any  # democli.exporters.EpisodeInfo
    args: dict[str, Any] = field(default_factory=dict)


def encode_episode(ctx: EncodeContext, item: tuple[Any, EncodeTask]) -> dict[str, Any]:
    """One episode encoded by the format's encoder (runs in a worker); item is (EpisodeRef, task)."""
    from democli.exporters import get

    ref, task = item
    encoder = get(ctx.format).encode
    if encoder is None:
        raise ValueError(f"the {ctx.format} export has no per-episode encoder")
    with ctx.job.open(task.info.id) as episode:
        result = encoder(ctx.job, task, episode)
    result["id"] = ref.id
    return result


def stat_picks(frames: int) -> np.ndarray:
    """The frames the per-episode image statistics sample: IMAGE_STAT_FRAMES evenly spaced."""
    return np.unique(np.linspace(0, frames - 1, IMAGE_STAT_FRAMES).round().astype(int))


def camera_stats(job: Any, episode: Any, path: str, frames: int, decoded: np.ndarray | None = None) -> dict[str, Any]:
    """One camera's per-episode statistics (``exporters.image_stats``) over the sampled frames:
    taken from ``decoded``, the exported frames the encoder already holds, where they are the
    source's frames (no ``--image-size`` on this camera); else read from the source as stored."""
    from democli.exporters import image_stats

    picks = stat_picks(frames)
    if decoded is not None and path not in job.resize:
        return image_stats(decoded[picks])
    # Downsampled row i is row i*stride; the statistics describe the source's frames, not resized ones.
    return image_stats(episode.read_frames(path, picks * job.stride))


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
    cleaned: list[Path] = field(default_factory=list)  # leftover temporary folders the write removed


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
    from democli.exporters import exact_stats, view
    from democli.exporters.vectors import clock_problem, read_frames
    from democli.formats import open_episode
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
    from democli.exporters import success_of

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
    from democli.exporters import EXPORTERS, ConsumerMissing, Mismatch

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


class ExportStage(Stage[ExportResult]):
    """export on the runner: ``prepare`` settles the export's clock, layout, splits, order and the
    statistics it must measure; the map (``episode_facts``) reads each episode's clock, metadata
    and statistics; ``reduce`` refuses what is off the clock and plans the job; ``write`` runs the
    format's writer (its encode pass through ``setup.map``) into an export folder, not a version,
    through the one atomic writer."""

    name = "export"
    version_needed = False  # IN may be a raw folder; OUT is an export folder
    keep_executor = True  # the encode pass runs on the facts pass's workers: their start-up is paid once
    map = episode_facts

    def __init__(
        self,
        *,
        to: str,
        split_layout: str,
        video: bool,
        codec: str,
        chunk: int,
        history: int,
        verify: bool,
        strict: bool,
        max_refused: float,
        prior: dict[str, Any] | None,
        fps: float | None,
        image_size: str | None,
        size: tuple[int, int] | None,
        image_fit: str,
    ) -> None:
        from democli.exporters import get

        self.to, self.exporter = to, get(to)
        self.split_layout, self.video, self.codec = split_layout, video, codec
        self.chunk, self.history, self.verify = chunk, history, verify
        self.strict, self.max_refused, self.prior = strict, max_refused, prior
        self.fps, self.image_size, self.size, self.image_fit = fps, image_size, size, image_fit

    def prepare(self, setup: Setup) -> None:
        from dataclasses import replace

        from democli.exporters import resize as resize_mod
        from democli.exporters import view
        from democli.exporters.vectors import downsample_factor, layout_of
        from democli.formats import open_episode
        from democli.stages import normalize as nstage

        inp, c, input_path = setup.inp, setup.contract, setup.input_path
        layout = layout_of(c)
        try:
            stride = downsample_factor(float(c.control_hz), self.fps)
        except ValueError as exc:
            raise UsageError(
                str(exc), hint="export --fps takes every k-th frame; resample to another rate is not done here"
            ) from None
        if stride > 1:
            layout = replace(layout, hz=float(c.control_hz) / stride)
        placements = resize_mod.plans(layout, self.size, self.image_fit)
        layout = resize_mod.resized_layout(layout, self.size)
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
        self.layout, self.stride, self.placements = layout, stride, placements
        self.splits_doc, self.stats_doc, self.split_of, self.refs, self.train = (
            splits_doc,
            stats_doc,
            split_of,
            refs,
            train,
        )
        self.have, self.missing, self.left_out = have, missing, left_out

    def items(self, setup: Setup) -> list[Any] | None:
        return list(self.refs)

    def context(self, setup: Setup) -> FactsContext:
        return FactsContext(
            str(setup.inp.root),
            setup.contract,
            self.layout,
            frozenset(r.id for r in self.refs),
            tuple(self.missing),
            self.train,
            self.stride,
            tuple(sorted(self.placements.items())),
        )

    def reduce(self, setup: Setup, results: Iterable[Result]) -> Outcome:
        from democli import __version__
        from democli.checks import emit
        from democli.exporters import EpisodeInfo, Job, not_carried
        from democli.exporters.source import source_facts
        from democli.stages import normalize as nstage
        from democli.version import MANIFEST, sha256_file

        inp, c, input_path = setup.inp, setup.contract, setup.input_path
        layout, train, split_of, have, size = self.layout, self.train, self.split_of, self.have, self.size
        facts = list(results)
        by_id = {f["id"]: f for f in facts}
        broken = [f for f in facts if f.get("error")]
        if broken:
            f = broken[0]
            raise InputError(
                f"episode {f['id']} cannot be read: {f['error']}",
                hint="validate and clean the version first; export needs every episode readable",
            )
        refs = self.refs
        off = [(r.id, by_id[r.id]["clock"]) for r in refs if by_id[r.id]["clock"]]
        max_refused = self.max_refused
        if not 0 <= max_refused <= 1:
            raise UsageError(f"--max-refused must be a share from 0 to 1, got {max_refused:g}")
        if off and (self.strict or len(off) > max_refused * len(refs)):
            lines = "; ".join(f"{i}: {p['code']} {p['message']}" for i, p in off[:5])
            more = f" (and {len(off) - 5} more)" if len(off) > 5 else ""
            share = (
                "" if self.strict else (f" ({len(off)} of {len(refs)}, over the --max-refused share {max_refused:g})")
            )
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
        refused = [
            emit(p["code"], f"refused from the export: {p['message']}", episode=i, key="timestamps") for i, p in off
        ]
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
        for path, feature in self.missing:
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
            video=self.video,
            codec=self.codec,
            chunk=self.chunk,
            history=self.history,
            stride=self.stride,
            resize=self.placements,
        )
        # the encode pass: the runner's executor and limits; a worker's failure is its episode's failed result
        job.mapper = lambda fn, context, items: setup.map(fn, context, items, self._encode_failed)
        facts_of_source = source_facts(inp.root, refs)
        job.extra.update(source=facts_of_source, robot_type=robot_type(c, facts_of_source))
        job.extra["uncarried"] = sorted({name for f in facts for name in f.get("uncarried", [])})
        exporter = self.exporter
        dropped = not_carried(
            [*self.left_out, *(exporter.drops(job) if exporter.drops else ()), *common_drops(job, facts_of_source)]
        )
        float64 = sorted({p for f in facts for p in f.get("float64", [])})
        source_hash = None
        if inp.manifest is not None:
            source_hash = sha256_file(inp.root / MANIFEST)
        provenance = {
            "democli": __version__,
            "format": self.to,
            "source": {"name": job.name, "manifest_sha256": source_hash, "contract": c.info()},
            "options": {
                "split_layout": self.split_layout,
                "video": self.video,
                "codec": self.codec if self.video else None,
                "chunk": self.chunk,
                "history": self.history,
                "fps": self.fps,
                "image_size": self.image_size,
                "image_fit": self.image_fit if size is not None else None,
            },
            "rate": {
                "control_hz": float(c.control_hz),
                "fps": layout.hz,
                "every": self.stride,
                "frames": "0, k, 2k, ... of each episode (k = every)",
            },
            "image_size": None
            if size is None
            else {
                "size": list(size),
                "fit": self.image_fit,
                "method": "area average (docs/export.md)",
                "cameras": {
                    cam: (self.placements[path].info() if path in self.placements else "already this size: not resized")
                    for path, cam in layout.images
                },
            },
            "stats": {"from_stats_json": sorted(p for p in have), "computed_by_export": sorted(computed)},
            "float64_narrowed": float64,
            "not_carried": dropped,
            "stats_cover": {"split": "train", "episodes": sum(1 for i in infos if i.split == "train")},
        }
        total_frames = sum(i.frames for i in infos)
        split_layout = "single" if exporter.split_folders else self.split_layout
        groups = (
            [(None, infos)]
            if split_layout == "single"
            else [(s, [i for i in infos if i.split == s]) for s in SPLIT_ORDER if any(i.split == s for i in infos)]
        )
        section = {
            "format": self.to,
            "episodes": len(refs),
            "frames": total_frames,
            "splits": {s: sum(1 for i in infos if i.split == s) for s in SPLIT_ORDER},
        }
        return Outcome(
            checked,
            refused,
            sections={"export": section},
            extra={
                "job": job,
                "infos": infos,
                "groups": groups,
                "split_layout": split_layout,
                "provenance": provenance,
                "dropped": dropped,
                "source_hash": source_hash,
                "frames": total_frames,
                "episodes": len(refs),
            },
        )

    def _encode_failed(self, item: Any, failure: Any) -> Result:
        """An encoding worker's failure, as the episode's failed result (item: (ref, task))."""
        return self.on_failure(item[0], failure)

    def report(self, setup: Setup, outcome: Outcome, make: Callable[..., dict[str, Any]]) -> dict[str, Any]:
        report = make(outcome.findings, outcome.checked, **outcome.sections)
        report["not_carried"] = outcome.extra["dropped"]
        report["verified"] = None
        report["export"]["image_size"] = outcome.extra["provenance"]["image_size"]  # per camera, from / to / fit
        return report

    def result(self, setup: Setup, outcome: Outcome, report: dict[str, Any]) -> ExportResult:
        x = outcome.extra
        assert setup.out is not None  # export always writes
        return ExportResult(report, setup.out, self.to, x["episodes"], x["frames"], not_carried=x["dropped"])

    def write(self, setup: Setup, outcome: Outcome, report: dict[str, Any], result: ExportResult) -> list[Path]:
        """The export folder through the one atomic writer (``--card-only``: the card rewritten in place)."""
        from dataclasses import fields

        from democli.exporters import card as card_mod
        from democli.exporters import package
        from democli.version import AtomicFolder

        x = outcome.extra
        job, infos, groups, provenance = x["job"], x["infos"], x["groups"], x["provenance"]
        split_layout, exporter, to, out = x["split_layout"], self.exporter, self.to, setup.out
        assert out is not None
        if self.prior is not None:
            rewritten = _rewrite_card(out, self.prior, job, exporter, groups, infos, split_layout, x["source_hash"])
            for f in fields(rewritten):
                setattr(result, f.name, getattr(rewritten, f.name))
            return []
        episode_map: dict[str, Any] = {}
        text = ""
        output = AtomicFolder(out, force=setup.run.force, replaceable=is_export, kind="export")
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
                provenance["video_copy"] = report["export"]["video_copy"] = dict(
                    sorted(job.extra["video_copy"].items())
                )
            if self.verify:  # before the card and the report, so both say what was verified
                # the check reads the source as this export did (--fps, --image-size): from export.json,
                # written now and again below with the verification in it
                output.write_document(EXPORT_MANIFEST, provenance)
                verified = run_verify(to, tmp, setup.input_path)
                provenance["verified"] = report["verified"] = verified
            for split, eps, _root in written:
                text = card_mod.render(job, exporter, eps, provenance, split, report)
                for rel, data in (
                    ("README.md", text),
                    (EXPORT_MANIFEST, provenance),
                    (
                        "splits.json",
                        self.splits_doc or {"episodes": self.split_of, "note": "no splits.json: all train"},
                    ),
                    ("stats.json", self.stats_doc or {"features": {}, "note": "no stats.json in the source"}),
                    ("export_stats.json", job.stats),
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
        result.card, result.episode_map, result.verify = text, episode_map, verified
        return list(output.cleaned)
