"""The dataset card (README.md in OUT): what the contract declares and what democli measured.

Its sections are the dataset-card guide's list, in order (``FIELDS``), then the
observation–action contract, the normalisation statistics, what the stages removed, and how to
load the export. A field democli cannot know (a camera's calibration, the teleoperation
interface, the licence…) is printed as "unknown — fill in `<contract field>`": the contract's
``card:`` block holds the human parts. Every value that comes from metadata or the contract is
escaped, so a card renders as text whatever the recordings say.

Deterministic: no wall-clock time; the date range comes from the episodes' first timestamps
when they are epoch seconds, else from dates in the session ids.
"""

from __future__ import annotations

import datetime as dt
import json
import re
from collections import Counter
from pathlib import Path
from typing import Any

from democli.exporters import EpisodeInfo, Exporter, Job

EPOCH_MIN = 946684800.0  # 2000-01-01: smaller first timestamps are a relative clock, not a date
SESSION_DATE = re.compile(r"(?<!\d)(20\d\d)[-_]?(0[1-9]|1[0-2])[-_]?(0[1-9]|[12]\d|3[01])(?!\d)")

# The guide's list, as the card's section titles, in its order.
FIELDS = (
    "Robot platform and end effector",
    "Cameras: models and calibration",
    "Teleoperation interface",
    "Action space",
    "Episodes and hours",
    "Episodes per task",
    "Operators",
    "Collection date range",
    "Known biases and limitations",
    "Licence",
)
# Where each human-supplied field lives in the contract.
CARD_KEYS = {
    "teleoperation": "card.teleoperation",
    "license": "card.license",
    "known_biases": "card.known_biases",
    "known_limitations": "card.known_limitations",
    "operator_demographics": "card.operator_demographics",
    "collection_dates": "card.collection_dates",
    "operator_count": "card.operator_count",
}

LOAD_HINT = {
    "lerobot": (
        "```python\nfrom lerobot.datasets.lerobot_dataset import LeRobotDataset\n"
        "ds = LeRobotDataset('democli/{name}', root='{root}', episodes={example})  # one split\n```"
    ),
    "rlds": (
        "```python\nimport tensorflow_datasets as tfds\n"
        "ds = tfds.builder_from_directory('{root}/{rlds_dir}').as_dataset(split='train')\n```"
    ),
    "robomimic": (
        "robomimic config: `train.data = '{root}/dataset.hdf5'`, `train.hdf5_filter_key = 'train'`, "
        "`train.hdf5_validation_filter_key = 'valid'`."
    ),
    "act": "ACT's `load_data(dataset_dir='{root}/train', num_episodes=N, ...)` reads `episode_N.hdf5`.",
    "diffusion-policy": (
        "```python\nfrom diffusion_policy.common.replay_buffer import ReplayBuffer\n"
        "rb = ReplayBuffer.copy_from_path('{root}/replay_buffer.zarr')\n```"
    ),
}

_MD_SPECIAL = re.compile(r"([\\`*\[\]|~])|(?<![0-9A-Za-z])_|_(?![0-9A-Za-z])")
_MD_LEADING = re.compile(r"^(?:([#+=-])|(\d+)([.)])(?=\s|$))")


def md(value: Any) -> str:
    """A value as inert Markdown text on one line: ``& < >`` as entities (no raw HTML), the
    characters that make links, emphasis, code or table cells backslashed, and a leading
    character that would start a heading, list or quote escaped."""
    text = value if isinstance(value, str) else json.dumps(value, sort_keys=True, ensure_ascii=False)
    text = " ".join(text.split())
    text = text.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")
    text = _MD_SPECIAL.sub(lambda m: "\\" + m.group(0), text)
    return _MD_LEADING.sub(lambda m: "\\" + m[1] if m[1] else m[2] + "\\" + m[3], text)


def unknown(field: str) -> str:
    return f"unknown — fill in `{field}`"


def _known(value: Any) -> bool:
    """Given, and not a placeholder (``contract infer`` writes ``platform: unknown``)."""
    if isinstance(value, str):
        return value.strip().lower() not in ("", "unknown", "null", "none")
    return value not in (None, [], {})


def _table(rows: list[tuple], head: tuple) -> str:
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(lines)


def _num(x: Any) -> str:
    return f"{float(x):.4g}"


def _flat(values: Any) -> list:
    out: list = []
    for v in values if isinstance(values, list) else [values]:
        out.extend(_flat(v) if isinstance(v, list) else [v])
    return out


def date_range(episodes: list[EpisodeInfo]) -> tuple[str, str] | None:
    """(first, last) ISO dates and where they came from, or None when nothing dates the episodes."""
    starts = [e.start_time for e in episodes if e.start_time is not None and e.start_time > EPOCH_MIN]
    if starts:
        day = lambda t: dt.datetime.fromtimestamp(t, dt.timezone.utc).date().isoformat()  # noqa: E731
        return f"{day(min(starts))} to {day(max(starts))}", "UTC, from the episodes' first timestamps"
    days = []
    for e in episodes:
        m = SESSION_DATE.search(str(e.metadata.get("session_id") or ""))
        if m:
            try:
                days.append(dt.date(int(m[1]), int(m[2]), int(m[3])).isoformat())
            except ValueError:
                continue
    if days:
        return f"{min(days)} to {max(days)}", "from the dates in the session ids"
    return None


def removed_by_stage(root: Path | None) -> list[tuple[str, int, str]]:
    """(stage, episodes removed, by what) for each version in IN's lineage, first stage first."""
    from democli.lineage import lineage

    if root is None or not (Path(root) / "dataset.json").is_file():
        return []
    rows = []
    for step in reversed(lineage(Path(root))):
        removed = step.removed
        why: Counter = Counter()
        for r in removed:
            codes = r.get("codes") or []
            why.update(codes if codes else [str(r.get("reason") or "unstated")])
        rows.append(
            (
                str(step.manifest["stage"]["command"]),
                len(removed),
                ", ".join(f"{k} x{v}" for k, v in sorted(why.items())),
            )
        )
    return rows


def _robot(c) -> list[str]:
    robot = c.robot or {}
    rows = [
        ("platform", md(robot["platform"]) if _known(robot.get("platform")) else unknown("robot.platform")),
        (
            "end effector",
            md(robot["end_effector"]) if _known(robot.get("end_effector")) else unknown("robot.end_effector"),
        ),
    ]
    rows += [(md(k), md(v)) for k, v in sorted(robot.items()) if k not in ("platform", "end_effector")]
    return [_table(rows, ("field", "value"))]


def _cameras(c, lay) -> list[str]:
    declared = c.cameras or {}
    names = list(dict.fromkeys([*lay.cameras, *sorted(declared)]))
    if not names:
        return ["No camera streams in this export (the contract declares none)."]
    rows = []
    for cam in names:
        spec = declared.get(cam) or {}
        shape = "x".join(map(str, lay.image_shapes[cam])) if cam in lay.image_shapes else "not exported"
        cells = [
            md(spec[f]) if _known(spec.get(f)) else unknown(f"cameras.{cam}.{f}")
            for f in ("model", "intrinsics", "extrinsics")
        ]
        rows.append((md(cam), shape, *cells))
    return [_table(rows, ("camera", "shape (HxWxC)", "model", "intrinsics", "extrinsics"))]


def _resized(provenance: dict) -> list[str]:
    """export --image-size: what each camera was resized from, and how (the shapes above are the exported ones)."""
    doc = provenance.get("image_size")
    if not doc:
        return []
    h, w = doc["size"]
    lines = [
        f"Images were resized to {h}x{w} by export (`--image-size {h}x{w} --image-fit {doc['fit']}`, "
        "area average); the image statistics are computed on the resized frames."
    ]
    for cam, p in sorted(doc["cameras"].items()):
        if isinstance(p, str):
            lines.append(f"- {md(cam)}: {p}.")
        else:
            pad = p["pad"]
            how = {
                "pad": f"scaled to {p['scaled'][0]}x{p['scaled'][1]}, padded with black "
                f"(top {pad['top']}, bottom {pad['bottom']}, left {pad['left']}, right {pad['right']})",
                "crop": f"its centre {p['crop'][2]}x{p['crop'][3]} (from row {p['crop'][0]}, column {p['crop'][1]}) "
                "scaled to fill",
                "stretch": "stretched (each axis scaled on its own)",
            }[p["fit"]]
            lines.append(f"- {md(cam)}: from {p['from'][0]}x{p['from'][1]}, {how}.")
    return [*lines, ""]


def _action_space(c, lay) -> list[str]:
    rows = []
    for p in lay.action:
        spec = c.keys[p.path]
        binary = spec.kind == "binary"
        field = f"actions.{spec.name}"
        units = md(p.units) if p.units else ("binary (0/1, no unit)" if binary else unknown(f"{field}.units"))
        frame = md(p.frame) if p.frame else ("not applicable (binary)" if binary else unknown(f"{field}.frame"))
        rng = f"[{_num(spec.range[0])}, {_num(spec.range[1])}]" if spec.range else unknown(f"{field}.range")
        rows.append(
            (
                f"{p.start}:{p.stop}",
                md(spec.name),
                units,
                frame,
                md(spec.kind),
                md(spec.action_type) if spec.action_type else "-",
                rng,
            )
        )
    if not rows:
        return ["This export carries no action vector."]
    return [
        f"One action vector of {lay.action_dim} dimensions per frame at {lay.hz:g} Hz (`action` in every format):",
        "",
        _table(rows, ("dims", "key", "units", "coordinate frame", "kind", "action type", "range")),
    ]


def _card_text(card: dict, key: str) -> str:
    v = card.get(key)
    if not _known(v):
        return unknown(CARD_KEYS[key])
    return "; ".join(md(x) for x in v) if isinstance(v, list) else md(v)


def _stats_rows(job: Job) -> list[tuple]:
    c, lay, rows = job.contract, job.layout, []
    for name, parts in (("observation.state", lay.state), ("action", lay.action)):
        st = job.stats.get(name)
        for p in parts:
            policy = c.normalize_keys.get(p.path.split("/", 1)[1], c.normalize_default)
            for d, dim in enumerate(p.names, start=p.start):
                if st is None:
                    rows.append((name, md(dim), md(policy), "-", "-", "-", "-", "-", "-"))
                    continue
                rows.append(
                    (name, md(dim), md(policy), *(_num(st[k][d]) for k in ("mean", "std", "min", "max", "q01", "q99")))
                )
    for _path, cam in lay.images:
        st = job.stats.get(f"observation.images.{cam}")
        if st:
            means, stds = _flat(st["mean"]), _flat(st["std"])
            for ch in range(len(means)):
                rows.append(
                    (
                        f"observation.images.{md(cam)}",
                        f"channel {ch}",
                        "[0, 1] per channel",
                        _num(means[ch]),
                        _num(stds[ch]),
                        _num(_flat(st["min"])[ch]),
                        _num(_flat(st["max"])[ch]),
                        _num(_flat(st["q01"])[ch]),
                        _num(_flat(st["q99"])[ch]),
                    )
                )
    return rows


def _export_report(report: dict | None, key: str):
    if not report:
        return None
    if key in report:
        return report[key]
    return (report.get("export") or {}).get(key)


def render(
    job: Job,
    exporter: Exporter,
    episodes: list[EpisodeInfo],
    provenance: dict,
    split: str | None,
    report: dict | None = None,
) -> str:
    from democli.exporters import package

    c, lay = job.contract, job.layout
    card = c.card or {}
    frames = sum(e.frames for e in episodes)
    hours = frames / lay.hz / 3600.0
    title = md(job.name) + (f" ({split} split)" if split else "")
    out = [
        f"# {title}",
        "",
        f"Exported by democli {provenance['democli']} as **{exporter.name}** ({exporter.description}) from "
        f"the version {md(provenance['source']['name'])} (dataset.json sha256 "
        f"`{provenance['source']['manifest_sha256']}`), contract {md(c.name)} {md(c.version)} "
        f"(sha256 `{c.sha256}`).",
        "",
    ]

    out += [f"## {FIELDS[0]}", "", *_robot(c), ""]
    out += [f"## {FIELDS[1]}", "", *_cameras(c, lay), "", *_resized(provenance)]
    out += [f"## {FIELDS[2]}", "", _card_text(card, "teleoperation"), ""]
    out += [f"## {FIELDS[3]}", "", *_action_space(c, lay), ""]

    splits = Counter(e.split for e in episodes)
    out += [
        f"## {FIELDS[4]}",
        "",
        f"{len(episodes)} episodes, {frames} frames, {hours:.3f} hours of data at the {lay.hz:g} Hz control rate.",
        "",
        _table(
            [
                (
                    s,
                    splits[s],
                    sum(e.frames for e in episodes if e.split == s),
                    f"{sum(e.frames for e in episodes if e.split == s) / lay.hz / 3600.0:.3f}",
                )
                for s in ("train", "val", "test")
                if splits[s]
            ],
            ("split", "episodes", "frames", "hours"),
        ),
        "",
    ]
    succ = Counter(str(e.metadata.get("success")) for e in episodes if "success" in e.metadata)
    if succ:
        out += ["Success flags: " + ", ".join(f"{md(k)}: {v}" for k, v in sorted(succ.items())) + ".", ""]

    tasks = Counter(e.task for e in episodes)
    out += [
        f"## {FIELDS[5]}",
        "",
        _table([(md(t) if t else "(no task text)", n) for t, n in sorted(tasks.items())], ("task", "episodes")),
        "",
    ]
    variants = Counter(str(e.metadata.get("task_variant")) for e in episodes)
    if any("task_variant" in e.metadata for e in episodes) and dict(variants) != dict(tasks):
        out += [
            "Per task variant:",
            "",
            _table([(md(k), v) for k, v in sorted(variants.items())], ("task_variant", "episodes")),
            "",
        ]

    ops = Counter(str(e.metadata["operator_id"]) for e in episodes if e.metadata.get("operator_id") is not None)
    untagged = sum(1 for e in episodes if e.metadata.get("operator_id") is None)
    if ops:
        count = f"{len(ops)} operators (from the episodes' operator_id)"
    elif _known(card.get("operator_count")):
        count = md(card["operator_count"]) + " operators (from the contract)"
    else:
        count = unknown(CARD_KEYS["operator_count"]) + " (no episode names its operator_id)"
    out += [
        f"## {FIELDS[6]}",
        "",
        count + (f"; {untagged} episodes name no operator" if ops and untagged else "") + ".",
        "",
        "Demographics: " + _card_text(card, "operator_demographics"),
        "",
    ]
    if ops:
        out += [_table([(md(k), v) for k, v in sorted(ops.items())], ("operator", "episodes")), ""]

    dates = date_range(episodes)
    if _known(card.get("collection_dates")):
        when = md(card["collection_dates"]) + " (from the contract)"
    elif dates:
        when = f"{dates[0]} ({dates[1]})"
    else:
        when = (
            unknown(CARD_KEYS["collection_dates"]) + " (the timestamps are not wall-clock seconds and the "
            "session ids hold no date)"
        )
    out += [f"## {FIELDS[7]}", "", when, ""]

    verified = (
        "consumer-verified by " + exporter.consumer
        if exporter.consumer_verified
        else "layout-checked, not consumer-verified (" + exporter.consumer + " is not on a package registry)"
    )
    out += [f"## {FIELDS[8]}", ""]
    for key, label in (("known_biases", "Known biases"), ("known_limitations", "Known limitations")):
        v = card.get(key)
        items = v if isinstance(v, list) else ([v] if _known(v) else [])
        out += [f"{label}:", ""] + ([f"- {md(x)}" for x in items] or [f"- {unknown(CARD_KEYS[key])}"]) + [""]
    out += ["What the export itself imposes:", "", f"- This format is {verified}."]
    if job.video:
        out += [
            f"- Video frames are lossy ({job.codec_name}); pixel values differ from the source within the "
            "tolerance stated in docs/export.md."
        ]
    if provenance.get("float64_narrowed"):
        out += [
            "- float64 source keys are stored as float32: "
            + ", ".join(md(p) for p in provenance["float64_narrowed"])
            + "."
        ]
    for item in _export_report(report, "not_carried") or []:
        out += [f"- Not carried into this format: {md(item.get('field'))} ({md(item.get('reason'))})."]
    out += [""]

    out += [f"## {FIELDS[9]}", "", md(card["license"]) if _known(card.get("license")) else unknown("card.license"), ""]
    extra = [(md(k), md(v)) for k, v in sorted(card.items()) if k not in CARD_KEYS]
    if extra:
        out += ["Other fields of the contract's card block:", "", _table(extra, ("field", "value")), ""]

    rows = []
    for vec, parts in (("state", lay.state), ("action", lay.action)):
        for p in parts:
            spec = c.keys[p.path]
            rows.append(
                (
                    vec,
                    f"{p.start}:{p.stop}",
                    md(p.path),
                    md(p.units) if p.units else "-",
                    md(p.frame) if p.frame else "-",
                    md(spec.kind) if spec.group == "actions" else "",
                    md(spec.dtype),
                )
            )
    out += [
        "## Observation–action contract",
        "",
        f"Contract {md(c.name)} {md(c.version)} (sha256 `{c.sha256}`, its text is the source version's "
        f"contract.yaml). Frame i is at i / {lay.hz:g} s; the measured times (seconds since each episode's "
        "first frame) travel as an extra feature (`timestamp_measured`).",
        "",
        _table(rows, ("vector", "dims", "key", "units", "frame", "kind", "source dtype")),
        "",
        "Dimension names: state "
        + ", ".join(md(n) for n in lay.state_names)
        + "; action "
        + ", ".join(md(n) for n in lay.action_names)
        + ".",
        "",
    ]
    if lay.images:
        out += ["Images: " + ", ".join(f"{md(path)} as camera {md(cam)}" for path, cam in lay.images) + ".", ""]
    ee = package.end_effector(c, lay)
    if ee:
        out += [
            f"End-effector position: state dims {ee['start']}:{ee['stop']} ({md(ee['key'])}, metres, frame "
            f"{md(ee['frame'] or 'unstated')}).",
            "",
        ]

    st = provenance["stats"]
    out += [
        "## Normalisation statistics",
        "",
        "Statistics are over the **train** split only and are the same in every split's export, so evaluation "
        "normalises like training. Per-key policies: default "
        + md(c.normalize_default)
        + (
            "; " + ", ".join(f"{md(k)}: {md(v)}" for k, v in sorted(c.normalize_keys.items()))
            if c.normalize_keys
            else ""
        )
        + ". std is the population std; image statistics are per channel in [0, 1], shaped (3, 1, 1).",
        "",
        "Quantiles (q01 … q99) come from democli normalize's fixed-width histogram over all train frames "
        "(within the recorded bin width of the true quantile; not lerobot's average of per-episode "
        "quantiles); keys normalize skipped (policy none: "
        + (", ".join(md(x) for x in st["computed_by_export"]) or "none")
        + ") were measured by export with the same accumulator. Per-episode statistics in the "
        "export's episode metadata are exact. All of them: `export_stats.json` (by vector) and `stats.json` "
        "(by key).",
        "",
        _table(_stats_rows(job), ("vector", "dimension", "policy", "mean", "std", "min", "max", "q01", "q99")),
        "",
    ]

    lineage_rows = removed_by_stage(job.root)
    out += ["## What each stage removed", ""]
    if lineage_rows:
        out += [
            _table(
                [(md(s), n, md(why) if why else "-") for s, n, why in lineage_rows],
                ("stage", "episodes removed", "why"),
            ),
            "",
            "`democli log` on the source version prints the lineage; `democli diff` names every episode.",
            "",
        ]
    else:
        out += ["The source is not a version folder: no stage has removed anything yet.", ""]
    refused = [f for f in (report or {}).get("findings") or [] if f.get("episode")]
    if refused:
        out += [
            f"Refused by the export: {len(refused)} episodes ("
            + ", ".join(f"{md(k)} x{v}" for k, v in sorted(Counter(f["code"] for f in refused).items()))
            + "), listed in `reports/export.json`.",
            "",
        ]

    verified_doc = _export_report(report, "verified")
    if verified_doc:
        out += [
            "## Verified",
            "",
            f"Loaded by {md(verified_doc.get('consumer'))} {md(verified_doc.get('version') or '')}: "
            + md(", ".join(map(str, verified_doc.get("checks") or [])) or "no checks listed")
            + ".",
            "",
        ]

    spec = package.spec_of(job, exporter.name)
    safe = re.sub(r"[^0-9A-Za-z_.-]", "_", job.name)  # inside code: nothing of the name may close the fence
    load = LOAD_HINT.get(exporter.name, "").format(
        name=safe, root="OUT", example="[0, 1, 2]", rlds_dir=spec["rlds_dir"]
    )
    out += [
        "## How to load",
        "",
        f"`{package.LOADER}` beside this card is a standalone PyTorch `Dataset` and `make_loader()` "
        f"(torch, numpy and {package.READERS[exporter.name]}; nothing of democli): observation history, action "
        "chunks (`chunk_size`), image transforms, this card's train statistics, one split at a time.",
        "",
        "```",
        f"python {package.LOADER} --split {split or 'train'} --batch-size 8 --chunk-size {job.chunk}",
        "```",
        "",
        "```python",
        "from load_dataset import make_loader",
        f"loader = make_loader(split='{split or 'train'}', batch_size=32, chunk_size={job.chunk}, "
        f"history={job.history})",
        "```",
        "",
        f"`{package.NOTEBOOK}` renders {package.NOTEBOOK_EPISODES} random episodes: RGB frames, the end-effector "
        "trajectory, the action profiles.",
        "",
        f"With the format's own consumer ({md(exporter.consumer)}):",
        "",
        load,
        "",
        "Episodes are written train, then val, then test (each in id order); `episode_map.json` maps each "
        "democli episode id to its place in this export and `splits.json` is the source's assignment.",
    ]
    if exporter.name == "lerobot":
        out += [
            "",
            "lerobot reads nothing from `info.json`'s `splits`: "
            + (
                "this is one split's own dataset."
                if split
                else "load one split by passing its episode indices (the ranges in `meta/info.json` `splits`) as "
                "`episodes=[...]`, or export with `--split-layout separate`."
            ),
        ]
    out += [""]
    return "\n".join(out)
