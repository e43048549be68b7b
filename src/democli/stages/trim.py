"""trim: cut idle stretches at an episode's ends (and, asked, inside it) in every stream (docs/trim.md).

Idle is T107's definition (``checks.timing.idle_mask``: the end effector slower than 5 mm/s over a
0.5 s window and no commanded change). That window blurs a stretch's edges by up to a quarter
second, so each stretch it finds is widened to the neighbouring frames that are at rest frame to
frame (no step from the frame before faster than 5 mm/s) and command nothing: the cut then ends where the command starts.

``plan_cuts`` is pure over the masks; ``trim_episode`` runs in a worker and writes the trimmed
episode as a new canonical file, as clean's repairs do.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from democli.checks import timing
from democli.checks.view import EpisodeView
from democli.contract import Contract
from democli.errors import UsageError
from democli.formats import READERS
from democli.formats.episode import EpisodeRef
from democli.report import REPORT_SCHEMA
from democli.stages.base import Outcome, Setup, Stage, StageResult
from democli.stages.clean import _read_all
from democli.version import read_sidecar, scratch_folder


@dataclass(frozen=True)
class TrimContext:
    root: str
    contract: Contract
    inside: bool  # also shorten idle stretches inside the episode
    keep_pause_s: float  # what an inside stretch keeps
    scratch: str | None  # where trimmed files go; None: work out the cuts, write nothing


def rest_mask(view: EpisodeView, ts: np.ndarray) -> np.ndarray:
    """Frames at rest from frame to frame: no step from the frame before faster than IDLE_SPEED on
    any position, and no commanded change (T107's command test)."""
    n = len(ts)
    rest = timing._no_command(view, n)
    dt = np.diff(ts)
    for _path, pos in view.positions():
        p = np.asarray(pos, dtype=np.float64)
        with np.errstate(invalid="ignore", divide="ignore"):
            fast = np.linalg.norm(np.diff(p, axis=0), axis=1) / np.where(dt > 0, dt, np.inf) >= timing.IDLE_SPEED
        rest[1:] &= ~fast  # a frame moves when it is somewhere else than the frame before
    return rest


def idle_runs(idle: np.ndarray, rest: np.ndarray) -> list[tuple[int, int]]:
    """Inclusive (first, last) frames of each T107 stretch widened over the rest frames around it."""
    from democli.checks.base import runs

    n = len(idle)
    out: list[tuple[int, int]] = []
    for a, b in runs(idle):
        while a > 0 and rest[a - 1]:
            a -= 1
        while b < n - 1 and rest[b + 1]:
            b += 1
        if out and a <= out[-1][1] + 1:
            out[-1] = (out[-1][0], max(out[-1][1], b))
        else:
            out.append((a, b))
    return out


def plan_cuts(
    stretches: list[tuple[int, int]], n: int, hz: float, inside: bool, keep_pause_s: float
) -> list[tuple[str, int, int]]:
    """(where, first, last) frame spans to cut: a stretch touching the start ("head") or the end
    ("tail") goes whole; with ``inside``, a stretch longer than ``keep_pause_s`` keeps its first
    frames covering that long a pause and loses the rest. An episode idle throughout is left alone."""
    if n == 0 or (len(stretches) == 1 and stretches[0] == (0, n - 1)):
        return []
    keep = int(round(keep_pause_s * hz))
    cuts = []
    for a, b in stretches:
        if a == 0:
            cuts.append(("head", a, b))
        elif b == n - 1:
            cuts.append(("tail", a, b))
        elif inside and b - a + 1 > keep:
            cuts.append(("inside", a + keep, b))
    return cuts


def _shift_for(ts: np.ndarray, cuts: list[tuple[str, int, int]]) -> np.ndarray:
    """Per frame, how much earlier it moves: the length of every inside cut before it, so the
    control clock stays regular across a cut."""
    shift = np.zeros(len(ts))
    for where, a, b in cuts:
        if where == "inside":
            shift[b + 1 :] += ts[b + 1] - ts[a]
    return shift


def _cut_raw(stamps: np.ndarray, data: np.ndarray, ts: np.ndarray, cuts, kept_first: int, kept_last: int):
    """A raw stream cut like the control stream: samples before the first kept tick and after the
    last one go (one neighbour either side stays, as clean's trim keeps, for resampling); samples
    inside an inside cut's span go, and later ones move earlier by the cut's length."""
    stamps = np.asarray(stamps, dtype=np.float64)
    lo = max(0, int(np.searchsorted(stamps, ts[kept_first], side="right")) - 1)
    hi = min(len(stamps), int(np.searchsorted(stamps, ts[kept_last], side="left")) + 1)
    keep = np.zeros(len(stamps), dtype=bool)
    keep[lo:hi] = True
    shift = np.zeros(len(stamps))
    removed = 0
    for where, a, b in cuts:
        if where != "inside":
            continue
        span = (stamps >= ts[a]) & (stamps < ts[b + 1])
        removed += int((span & keep).sum())
        keep &= ~span
        shift[stamps >= ts[b + 1]] += ts[b + 1] - ts[a]
    return data[keep], stamps[keep] - shift[keep], int(len(stamps) - keep.sum())


def remap_segments(segments: list[dict[str, Any]], kept: np.ndarray) -> list[dict[str, Any]]:
    """Annotation segments (frame indices, inclusive) onto the kept frames; one wholly cut goes."""
    new_index = np.cumsum(kept) - 1
    out = []
    for seg in segments:
        s, e = int(seg["start"]), min(int(seg["end"]), len(kept) - 1)
        inside = np.flatnonzero(kept[s : e + 1]) + s if s <= e else np.array([], dtype=int)
        if len(inside):
            out.append({**seg, "start": int(new_index[inside[0]]), "end": int(new_index[inside[-1]])})
    return out


def trim_annotation(doc: dict[str, Any], kept: np.ndarray) -> dict[str, Any]:
    """An annotation sidecar with every segment list (resolved, proposal, each annotator) remapped."""
    out = dict(doc)
    if out.get("segments"):
        out["segments"] = remap_segments(out["segments"], kept)
    if isinstance(out.get("proposal"), dict) and out["proposal"].get("segments"):
        out["proposal"] = {**out["proposal"], "segments": remap_segments(out["proposal"]["segments"], kept)}
    if isinstance(out.get("annotators"), dict):
        out["annotators"] = {
            name: (
                {**e, "segments": remap_segments(e["segments"], kept)}
                if isinstance(e, dict) and e.get("segments")
                else e
            )
            for name, e in out["annotators"].items()
        }
    return out


def trim_episode(ctx: TrimContext, ref: EpisodeRef) -> dict[str, Any]:
    """Cut one episode: {"id", "cuts", "frames_before", "frames_removed", "seconds_removed", "file",
    "kept" (the kept-frame mask as a list, when something was cut), "note"}."""
    from democli.formats.writer import write_episode
    from democli.version import file_hash

    with READERS[ref.format].open(Path(ctx.root), ref) as episode:
        view = EpisodeView(episode, ctx.contract)
        result: dict[str, Any] = {
            "id": ref.id,
            "cuts": [],
            "frames_before": None,
            "frames_removed": 0,
            "seconds_removed": 0.0,
            "file": None,
            "kept": None,
            "note": None,
        }
        ts = view.clean_timestamps
        if ts is None:
            result["note"] = "timestamps not clean (T101-T103): not trimmed"
            return result
        ts = np.asarray(ts, dtype=np.float64)
        n = len(ts)
        result["frames_before"] = n
        idle = timing.idle_mask(view) if view.positions() else None
        if idle is None:
            result["note"] = "no finite positions (quality.position) to judge motion by: not trimmed"
            return result
        spans = plan_cuts(
            idle_runs(idle, rest_mask(view, ts)), n, ctx.contract.control_hz, ctx.inside, ctx.keep_pause_s
        )
        if not spans:
            return result
        kept = np.ones(n, dtype=bool)
        for where, a, b in spans:
            kept[a : b + 1] = False
            end = ts[b + 1] if b + 1 < n else ts[b] + 1.0 / ctx.contract.control_hz
            seconds = float(end - ts[a])
            result["cuts"].append(
                {"where": where, "start": a, "end": b, "frames": b - a + 1, "seconds": round(seconds, 4)}
            )
        result["frames_removed"] = int(n - kept.sum())
        result["seconds_removed"] = round(sum(c["seconds"] for c in result["cuts"]), 4)
        result["kept"] = kept.tolist()
        if ctx.scratch is None:
            return result
        content = _read_all(view)
        metadata = episode.metadata_raw
        shift = _shift_for(ts, spans)
        first, last = int(np.argmax(kept)), int(n - 1 - np.argmax(kept[::-1]))
        new_ts = ts[kept] - shift[kept]
        observations = {k: v[kept] if v is not None and len(v) == n else v for k, v in content["observations"].items()}
        captures = {
            k: (np.asarray(v, dtype=np.float64)[kept] - shift[kept]) if v is not None and len(v) == n else v
            for k, v in content["observation_timestamps"].items()
        }
        acts = content["actions"]
        actions = acts[kept] if isinstance(acts, np.ndarray) else {k: v[kept] for k, v in acts.items()}
        steps = {k: v[kept] if v is not None and len(v) == n else v for k, v in content["steps"].items()}
        raw = {}
        for name, (data, stamps) in sorted(content["raw"].items()):
            if data is None or stamps is None or len(stamps) != len(data):
                raw[name] = (data, stamps)
                continue
            d, s, gone = _cut_raw(stamps, data, ts, spans, first, last)
            raw[name] = (d, s)
            result.setdefault("raw_removed", {})[name] = gone
        target = Path(ctx.scratch) / f"{ref.id}.h5"
        write_episode(  # in the open file: StoredFrames copy their chunks from it
            target,
            timestamps=new_ts,
            observations=observations,
            actions=actions,
            metadata=metadata,
            observation_timestamps=captures or None,
            raw=raw or None,
            steps=steps or None,
        )
    result["file"] = {
        "name": target.name,
        "hash": file_hash(target),
        "frames": int(kept.sum()),
        "bytes": target.stat().st_size,
    }
    return result


# -- the stage ---------------------------------------------------------------------------------

DEFAULT_KEEP_PAUSE_S = 0.5


@dataclass
class TrimResult(StageResult):
    report: dict[str, Any]
    out: Path | None = None
    cleaned: list[Path] = field(default_factory=list)


class TrimStage(Stage[TrimResult]):
    """Cut the idle head and tail of every episode (``inside``: also shorten inner idle stretches
    to ``keep_pause_s``); every stream cut alike, each cut in the report and trim.json."""

    name = "trim"
    removes = True  # an empty removed.json: trim keeps every episode
    unread = "kept untrimmed"
    map = trim_episode

    def __init__(self, inside: bool = False, keep_pause_s: float | None = None) -> None:
        if keep_pause_s is not None and not inside:
            raise UsageError("--keep-pause applies to --inside only", hint="add --inside to shorten inner pauses")
        keep = DEFAULT_KEEP_PAUSE_S if keep_pause_s is None else keep_pause_s
        if not (keep >= 0 and np.isfinite(keep)):
            raise UsageError(f"--keep-pause must be 0 or more seconds, got {keep:g}")
        self.inside, self.keep = inside, keep
        self.scratch: Path | None = None

    def prepare(self, setup: Setup) -> None:
        self.scratch = scratch_folder(setup.out, "trim") if setup.out is not None else None

    def context(self, setup: Setup) -> TrimContext:
        scratch = str(self.scratch) if self.scratch else None
        return TrimContext(str(setup.inp.root), setup.contract, self.inside, self.keep, scratch)

    def reduce(self, setup: Setup, results: Iterable[dict[str, Any]]) -> Outcome:
        results = list(results)
        cuts = {
            r["id"]: {k: r[k] for k in ("frames_before", "frames_removed", "seconds_removed", "cuts", "note")}
            | ({"raw_removed": r["raw_removed"]} if r.get("raw_removed") else {})
            for r in results
            if not r.get("error")
        }
        section = {
            "inside": self.inside,
            "keep_pause_s": self.keep if self.inside else None,
            "frames_removed": sum(c["frames_removed"] for c in cuts.values()),
            "seconds_removed": round(sum(c["seconds_removed"] for c in cuts.values()), 4),
            "trimmed": sum(1 for c in cuts.values() if c["frames_removed"]),
            "episodes": {eid: c for eid, c in sorted(cuts.items()) if c["frames_removed"] or c["note"]},
        }
        outcome = Outcome(
            len(results),
            list(setup.unread),
            sections={"trim": section},
            options={"inside": self.inside, "keep_pause_s": section["keep_pause_s"]},
        )
        if setup.out is not None:
            self._plan(setup, outcome, results, section)
        return outcome

    def _plan(self, setup: Setup, outcome: Outcome, results: list[dict[str, Any]], section: dict[str, Any]) -> None:
        """Each trimmed episode's new file from the scratch folder, its annotation's segments
        following its frames; the statistics of the untrimmed frames are not carried."""
        inp = setup.inp
        assert self.scratch is not None
        entries = {e["id"]: e for e in inp.version["episodes"]}
        recorded = inp.manifest.get("sidecars", {}) if inp.manifest is not None else {}
        by_id = {r["id"]: r for r in results}
        episodes, files = [], {}
        sidecars: dict[str, Any] = {"stats.json": None}
        for eid, entry in sorted(entries.items()):
            r = by_id.get(eid, {})
            new = r.get("file")
            if new is None:
                files[entry["source"]["path"]] = inp.root / entry["source"]["path"]
                episodes.append(entry)
                continue
            rel = f"episodes/{eid}.h5"
            files[rel] = self.scratch / new["name"]
            source = {"path": rel, "locator": None}
            episodes.append(
                {"id": eid, "source": source, "hash": new["hash"], "frames": new["frames"], "bytes": new["bytes"]}
            )
            note = f"annotations/{eid}.json"
            if note in recorded:  # its segments follow the frames
                doc = json.loads(read_sidecar(inp.root, note))
                sidecars[note] = trim_annotation(doc, np.asarray(r["kept"], dtype=bool))
        sidecars["trim.json"] = {
            "schema": REPORT_SCHEMA,
            "stage": "trim",
            "inside": section["inside"],
            "keep_pause_s": section["keep_pause_s"],
            "episodes": section["episodes"],
        }
        outcome.episodes, outcome.files, outcome.sidecars = episodes, files, sidecars

    def result(self, setup: Setup, outcome: Outcome, report: dict[str, Any]) -> TrimResult:
        return TrimResult(report)

    def close(self) -> None:
        if self.scratch is not None:
            shutil.rmtree(self.scratch, ignore_errors=True)
