"""The per-episode annotation sidecar ``annotations/<episode_id>.json`` (docs/annotations.md).

One JSON document per episode, schema version 1:

    {"schema_version": 1, "episode": id, "task_variant": str|null,
     "success": {"value": bool, "set_by": "machine"|"annotator"|"adjudicated", "by": [...]} | null,
     "failure_mode": str|null,
     "segments": [{"label", "start", "end"}], "segments_set_by": same choices | null,
     "notes": str, "proposal": {...} | null, "annotators": {name: entry}}

The top-level fields are the resolved view (what filter, split and export read); the
machine proposal and every annotator's own entry are kept beside it, so nothing an
annotator said is lost when the view is resolved again.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from democli.errors import InputError
from democli.version import safe_relpath

SCHEMA_VERSION = 1
FOLDER = "annotations"
SET_BY = ("machine", "annotator", "adjudicated")
HUMAN = ("annotator", "adjudicated")


def relpath(episode_id: str) -> str:
    """The sidecar's path inside a version; refuses ids that would leave annotations/."""
    if not isinstance(episode_id, str) or not episode_id or "/" in episode_id or episode_id.startswith("."):
        raise InputError(
            f"episode id {episode_id!r} cannot name an annotation file",
            hint="episode ids are file names without '/' (DESIGN §3)",
        )
    return safe_relpath(f"{FOLDER}/{episode_id}.json")


def empty(episode_id: str, task_variant: str | None = None) -> dict[str, Any]:
    return {
        "schema_version": SCHEMA_VERSION,
        "episode": episode_id,
        "task_variant": task_variant,
        "success": None,
        "failure_mode": None,
        "segments": [],
        "segments_set_by": None,
        "notes": "",
        "proposal": None,
        "annotators": {},
    }


def _segments(value: Any, where: str) -> list[dict[str, Any]]:
    if not isinstance(value, list):
        raise InputError(f"{where}: segments must be a list")
    out = []
    for i, seg in enumerate(value):
        if (
            not isinstance(seg, dict)
            or not isinstance(seg.get("label"), str)
            or not all(isinstance(seg.get(k), int) and not isinstance(seg.get(k), bool) for k in ("start", "end"))
            or seg["start"] < 0
            or seg["end"] < seg["start"]
        ):
            raise InputError(f"{where}: segment {i} must be {{label, start, end}} with 0 <= start <= end")
        out.append({"label": seg["label"], "start": seg["start"], "end": seg["end"]})
    return out


def check(doc: Any, where: str) -> dict[str, Any]:
    """A sidecar as read from disk, checked field by field; InputError names the file and field."""
    if not isinstance(doc, dict):
        raise InputError(f"{where}: an annotation is a JSON object")
    version = doc.get("schema_version")
    if version != SCHEMA_VERSION:
        raise InputError(
            f"{where}: schema_version {version!r} is not supported (expected {SCHEMA_VERSION})",
            hint="it was written by another democli release; re-run democli annotate",
        )
    s = doc.get("success")
    if s is not None and (
        not isinstance(s, dict) or not isinstance(s.get("value"), bool) or s.get("set_by") not in SET_BY
    ):
        raise InputError(f"{where}: success must be null or {{value: bool, set_by: {'|'.join(SET_BY)}}}")
    _segments(doc.get("segments", []), where)
    annotators = doc.get("annotators", {})
    if not isinstance(annotators, dict):
        raise InputError(f"{where}: annotators must map names to entries")
    for name, entry in annotators.items():
        if not isinstance(entry, dict) or not (entry.get("success") is None or isinstance(entry["success"], bool)):
            raise InputError(f"{where}: annotator {name!r}: success must be true, false or null")
        _segments(entry.get("segments", []), f"{where}: annotator {name!r}")
    return doc


def read(root: Path, episode_id: str) -> dict[str, Any] | None:
    """The episode's sidecar in version ``root``, or None when it has none."""
    path = Path(root) / relpath(episode_id)
    if not path.is_file():
        return None
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (ValueError, UnicodeDecodeError) as exc:
        raise InputError(f"{path} is not valid JSON: {exc}", hint="re-run democli annotate to rewrite it") from None
    return check(doc, str(path))


def read_all(root: Path, ids: list[str]) -> dict[str, dict[str, Any]]:
    out = {}
    for eid in ids:
        doc = read(root, eid)
        if doc is not None:
            out[eid] = doc
    return out


def resolve(doc: dict[str, Any], tolerance: int, adjudicator: str | None = None) -> dict[str, Any]:
    """Recompute the top-level view from the proposal and the annotators' entries.

    success: the adjudicator's label, else the annotators' when all who labelled agree, else
    the machine proposal (disagreement leaves the episode to adjudication). Segments: the
    adjudicator's, else the first annotator's (by name) when every annotator's boundaries are
    within ``tolerance`` of theirs, else the proposal's. failure_mode and notes follow success.
    """
    out = dict(doc)
    names = sorted(doc.get("annotators", {}))
    entries = {n: doc["annotators"][n] for n in names}
    proposal = doc.get("proposal") or {}
    labelled = [n for n in names if isinstance(entries[n].get("success"), bool)]
    judge = adjudicator if adjudicator in entries else next((n for n in names if entries[n].get("adjudicator")), None)
    success = None
    failure_mode = None
    if judge is not None and isinstance(entries[judge].get("success"), bool):
        success = {"value": entries[judge]["success"], "set_by": "adjudicated", "by": [judge]}
        failure_mode = entries[judge].get("failure_mode")
    elif labelled and len({entries[n]["success"] for n in labelled}) == 1:
        success = {"value": entries[labelled[0]]["success"], "set_by": "annotator", "by": labelled}
        modes = [entries[n].get("failure_mode") for n in labelled if entries[n].get("failure_mode")]
        failure_mode = modes[0] if modes else None
    elif isinstance(proposal.get("success"), bool):
        success = {"value": proposal["success"], "set_by": "machine", "by": [proposal.get("by", "machine")]}
    out["success"] = success
    out["failure_mode"] = failure_mode if success is None or success["set_by"] != "machine" else None
    segmented = [n for n in names if entries[n].get("segments")]
    if judge is not None and entries[judge].get("segments"):
        out["segments"], out["segments_set_by"] = entries[judge]["segments"], "adjudicated"
    elif segmented and all(
        boundaries_agree(entries[segmented[0]]["segments"], entries[n]["segments"], tolerance) for n in segmented[1:]
    ):
        out["segments"], out["segments_set_by"] = entries[segmented[0]]["segments"], "annotator"
    elif proposal.get("segments"):
        out["segments"], out["segments_set_by"] = proposal["segments"], "machine"
    else:
        out["segments"], out["segments_set_by"] = [], None
    notes = [f"{n}: {entries[n]['notes']}" for n in names if entries[n].get("notes")]
    out["notes"] = "\n".join(notes)
    return out


def boundary_frames(segments: list[dict[str, Any]]) -> dict[str, int]:
    """Where each labelled segment starts; the first segment's start is the episode's, not a boundary."""
    ordered = sorted(segments, key=lambda s: (s["start"], s["end"]))
    return {s["label"]: s["start"] for s in ordered[1:]}


def boundaries_agree(a: list[dict[str, Any]], b: list[dict[str, Any]], tolerance: int) -> bool:
    fa, fb = boundary_frames(a), boundary_frames(b)
    return set(fa) == set(fb) and all(abs(fa[k] - fb[k]) <= tolerance for k in fa)


def for_filter(doc: dict[str, Any] | None) -> dict[str, Any] | None:
    """The sidecar in the shape stages.metrics.resolve_success reads: a person's label (an
    adjudication, or annotators who agree) outranks metadata; a machine proposal does not."""
    if not doc or doc.get("schema_version") != SCHEMA_VERSION:
        return doc
    s = doc.get("success")
    if not isinstance(s, dict) or not isinstance(s.get("value"), bool):
        return {}
    return {"success": {"value": s["value"], "status": "adjudicated" if s["set_by"] in HUMAN else "proposed"}}


def human_failure_mode(doc: dict[str, Any] | None) -> str | None:
    if not doc or doc.get("schema_version") != SCHEMA_VERSION:
        return None
    s = doc.get("success")
    mode = doc.get("failure_mode")
    human = isinstance(s, dict) and s.get("set_by") in HUMAN
    return mode if human and isinstance(mode, str) and mode else None


def export_fields(root: Path, episode_id: str, metadata: dict | None) -> dict[str, Any] | None:
    """What an export carries for an annotated episode, or None when it has no sidecar.

    success by filter's precedence: a person's label (adjudicated, or annotators who agree),
    else the metadata's, else the machine proposal; ``success_source`` says which.
    """
    doc = read(root, episode_id)
    if doc is None:
        return None
    s = doc.get("success")
    md = metadata or {}
    if isinstance(s, dict) and s.get("set_by") in HUMAN:
        success, source = s["value"], "annotation"
    elif isinstance(md.get("success"), bool):
        success, source = md["success"], "metadata"
    elif isinstance(s, dict):
        success, source = s["value"], "proposal"
    else:
        success, source = None, None
    return {
        "success": success,
        "success_source": source,
        "failure_mode": human_failure_mode(doc) or md.get("failure_mode"),
        "segments": list(doc.get("segments") or []),
        "segments_set_by": doc.get("segments_set_by"),
    }


def frame_labels(segments: list[dict[str, Any]], frames: int) -> list[str]:
    """The sub-task label of every frame ('' where no segment covers it; a later segment wins)."""
    out = [""] * frames
    for seg in sorted(segments, key=lambda s: (s["start"], s["end"])):
        for i in range(max(0, seg["start"]), min(frames, seg["end"] + 1)):
            out[i] = seg["label"]
    return out


def subtasks_json(segments: list[dict[str, Any]]) -> str:
    return json.dumps(
        [{"label": s["label"], "start": s["start"], "end": s["end"]} for s in segments],
        sort_keys=True,
        separators=(",", ":"),
    )
