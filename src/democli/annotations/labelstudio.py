"""Label Studio round trips: a labelling config, import tasks, and reading a JSON export back.

Formats follow Label Studio's documentation (task format, TimelineLabels, Choices, TextArea):

- a task is ``{"data": {"video": URL, "episode": id, ...}, "predictions": [{"model_version",
  "result": [...]}]}``; the machine proposal goes in as a prediction, so annotators start
  from it;
- a TimelineLabels region is ``{"type": "timelinelabels", "value": {"ranges": [{"start",
  "end"}], "timelinelabels": [label]}}`` with frames counted from 1 as the video player
  shows them (democli counts from 0: start 1 is frame 0); a range switched off in the
  editor (``"enabled": false``) is not read;
- a JSON export is the list of tasks with ``annotations``, each with ``completed_by``
  (a user id, or a user object with an email in newer releases) and ``result``.
"""

from __future__ import annotations

import hashlib
from typing import Any
from xml.sax.saxutils import quoteattr

from democli.errors import InputError

VIDEO = "video"
SUBTASKS = "subtasks"
SUCCESS = "success"
FAILURE_MODE = "failure_mode"
NOTES = "notes"
CHOICES = {"success": True, "failure": False}


def labeling_config(subtasks: tuple[str, ...], fps: float) -> str:
    labels = "\n".join(f"    <Label value={quoteattr(s)}/>" for s in subtasks)
    return f"""<View>
  <Header value="$episode"/>
  <Video name="{VIDEO}" value="$video" frameRate="{fps:g}" timelineHeight="120"/>
  <TimelineLabels name="{SUBTASKS}" toName="{VIDEO}">
{labels}
  </TimelineLabels>
  <Header value="Did the episode succeed?"/>
  <Choices name="{SUCCESS}" toName="{VIDEO}" choice="single" showInline="true" required="true">
    <Choice value="success"/>
    <Choice value="failure"/>
  </Choices>
  <TextArea name="{FAILURE_MODE}" toName="{VIDEO}" maxSubmissions="1" rows="1" placeholder="failure mode, if it failed"/>
  <TextArea name="{NOTES}" toName="{VIDEO}" rows="2" placeholder="notes"/>
</View>
"""


def _region_id(*parts: Any) -> str:
    # Label Studio wants an id per region; derived from content so the file is deterministic.
    return hashlib.sha256("\x00".join(map(str, parts)).encode()).hexdigest()[:10]


def result_items(success: bool | None, segments: list[dict[str, Any]], eid: str) -> list[dict[str, Any]]:
    out = []
    for seg in segments:
        out.append(
            {
                "id": _region_id(eid, seg["label"]),
                "from_name": SUBTASKS,
                "to_name": VIDEO,
                "type": "timelinelabels",
                "value": {
                    "ranges": [{"start": seg["start"] + 1, "end": seg["end"] + 1}],
                    "timelinelabels": [seg["label"]],
                },
            }
        )
    if success is not None:
        out.append(
            {
                "id": _region_id(eid, SUCCESS),
                "from_name": SUCCESS,
                "to_name": VIDEO,
                "type": "choices",
                "value": {"choices": ["success" if success else "failure"]},
            }
        )
    return out


def task(
    eid: str, url: str, frames: int, fps: float, task_variant: str | None, proposal: dict[str, Any] | None
) -> dict[str, Any]:
    t: dict[str, Any] = {
        "data": {"video": url, "episode": eid, "frames": frames, "fps": fps, "task_variant": task_variant}
    }
    if proposal and (proposal.get("segments") or isinstance(proposal.get("success"), bool)):
        t["predictions"] = [
            {
                "model_version": proposal.get("by", "democli annotate auto"),
                "result": result_items(proposal.get("success"), proposal.get("segments") or [], eid),
            }
        ]
    return t


def annotator_name(completed_by: Any) -> str:
    if isinstance(completed_by, dict):
        email = completed_by.get("email")
        if isinstance(email, str) and email:
            return email
        completed_by = completed_by.get("id")
    if isinstance(completed_by, (int, str)) and not isinstance(completed_by, bool) and str(completed_by):
        return f"user_{completed_by}" if isinstance(completed_by, int) else str(completed_by)
    raise InputError(f"an annotation's completed_by is {completed_by!r}; expected a user id or a user object")


def _entry(result: list[Any], where: str) -> dict[str, Any]:
    success: bool | None = None
    failure_mode = None
    notes: list[str] = []
    spans: dict[str, list[int]] = {}
    for item in result:
        if not isinstance(item, dict) or not isinstance(item.get("value"), dict):
            continue
        name, value = item.get("from_name"), item["value"]
        if name == SUCCESS and isinstance(value.get("choices"), list) and value["choices"]:
            choice = value["choices"][0]
            if choice not in CHOICES:
                raise InputError(f"{where}: success choice {choice!r}; expected success or failure")
            success = CHOICES[choice]
        elif name == SUBTASKS:
            labels = value.get("timelinelabels") or []
            for rng in value.get("ranges") or []:
                if isinstance(rng, dict) and rng.get("enabled") is False:  # switched off in the editor
                    continue
                try:
                    a, b = round(float(rng["start"])) - 1, round(float(rng["end"])) - 1
                except (KeyError, TypeError, ValueError):
                    raise InputError(f"{where}: a timeline range needs numeric start and end") from None
                if a < 0 or b < a:
                    raise InputError(f"{where}: timeline range {rng} is not 1 <= start <= end")
                for label in labels:
                    span = spans.setdefault(str(label), [a, b])
                    span[0], span[1] = min(span[0], a), max(span[1], b)
        elif name in (FAILURE_MODE, NOTES):
            text = " ".join(str(x) for x in value.get("text") or [] if str(x).strip()).strip()
            if name == FAILURE_MODE:
                failure_mode = text or None
            elif text:
                notes.append(text)
    segments = sorted(
        ({"label": k, "start": v[0], "end": v[1]} for k, v in spans.items()),
        key=lambda s: (s["start"], s["end"], s["label"]),
    )
    return {"success": success, "failure_mode": failure_mode, "segments": segments, "notes": "\n".join(notes)}


def parse_export(tasks: Any, source: str) -> dict[str, dict[str, dict[str, Any]]]:
    """A Label Studio JSON export → {episode id: {annotator: entry}}. Cancelled (skipped)
    annotations are left out; an annotator's later annotation of a task replaces an earlier one."""
    if not isinstance(tasks, list):
        raise InputError(
            f"{source}: a Label Studio JSON export is a list of tasks",
            hint="export the project as JSON (not JSON-MIN or CSV)",
        )
    out: dict[str, dict[str, dict[str, Any]]] = {}
    for i, t in enumerate(tasks):
        if not isinstance(t, dict) or not isinstance(t.get("data"), dict):
            raise InputError(f"{source}: task {i} has no data object")
        eid = t["data"].get("episode")
        if not isinstance(eid, str) or not eid:
            raise InputError(
                f"{source}: task {t.get('id', i)} has no data.episode",
                hint="import the tasks written by democli annotate export",
            )
        anns = t.get("annotations") or []
        if not isinstance(anns, list):
            raise InputError(f"{source}: task {t.get('id', i)}: annotations must be a list")
        ordered = sorted(
            (a for a in anns if isinstance(a, dict)),
            key=lambda a: (str(a.get("updated_at") or ""), str(a.get("id") or "")),
        )
        for a in ordered:
            if a.get("was_cancelled"):
                continue
            name = annotator_name(a.get("completed_by"))
            where = f"{source}: task {t.get('id', i)} ({eid}), annotation {a.get('id')}"
            entry = _entry(a.get("result") or [], where)
            entry["source"] = {"tool": "label-studio", "task": t.get("id"), "annotation": a.get("id")}
            out.setdefault(eid, {})[name] = entry
    return out
