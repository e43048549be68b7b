"""filter: quality metrics and composite scores; with -o, a version without the dropped episodes."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from democli.errors import UsageError
from democli.pipeline import RunOptions, run_stage
from democli.stages.filter import FilterResult as FilterResult
from democli.stages.filter import FilterStage
from democli.stages.filter import check_ids as check_ids
from democli.stages.filter import measure as measure
from democli.stages.metrics import parse_weights


def filter_episodes(
    input_path: Path,
    *,
    out: Path | None = None,
    contract: Path | None = None,
    drop_bottom: float | None = None,
    weights: str | None = None,
    keep_failures: bool = False,
    keep_ids: Path | None = None,
    drop_ids: Path | None = None,
    new_contract: bool = False,
    input_format: str = "auto",
    run: RunOptions | None = None,
) -> FilterResult:
    """Score every episode, decide drops (DESIGN §6); with ``out``, write the filtered version.

    ``keep_ids`` / ``drop_ids``: a file of episode ids (``read_id_list``); the list alone then
    decides what is dropped (reason ``list``), every id checked against the input first."""
    if drop_bottom is not None and not 0 <= drop_bottom < 1:
        raise UsageError(f"--drop-bottom must be at least 0 and below 1, got {drop_bottom:g}")
    if keep_ids is not None and drop_ids is not None:
        raise UsageError("--keep-ids and --drop-ids cannot be given together", hint="give one list")
    listed = keep_ids if keep_ids is not None else drop_ids
    option = "--keep-ids" if keep_ids is not None else "--drop-ids"
    if listed is not None and (drop_bottom is not None or keep_failures):
        raise UsageError(
            f"{option} decides alone what is dropped; it cannot be combined with --drop-bottom or --keep-failures",
            hint="run filter twice: once by list, once by score",
        )
    ids = read_id_list(listed, option) if listed is not None else None
    stage = FilterStage(parse_weights(weights), drop_bottom, keep_failures, ids, keep_ids is not None, listed, option)
    return run_stage(
        stage, input_path, out, contract=contract, new_contract=new_contract, input_format=input_format, run=run
    )


ID_LIST_LIMIT = 64 << 20  # ~2.5 million ids of 25 characters


def read_id_list(path: Path, option: str) -> list[str]:
    """Episode ids from ``path``: one id a line (blank lines and ``#`` comments skipped), or JSON —
    a list of ids, or an object whose ``episode`` values at any depth are the ids (what ``report``
    and ``diff`` print: findings, worst-episodes tables) or whose ``episodes`` is a manifest's list."""
    import json

    from democli.safepath import read_named_text

    # a regular file of at most ID_LIST_LIMIT bytes: a FIFO or /dev/zero is refused, never read
    text = read_named_text(path, ID_LIST_LIMIT, option=option, hint="give a text file with one episode id a line")
    stripped = text.lstrip()
    if stripped[:1] in ("[", "{"):
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise UsageError(
                f"{option} {path} is not valid JSON (line {exc.lineno}: {exc.msg})",
                hint="give one episode id a line, or the JSON that democli report prints",
            ) from None
        ids = _json_ids(data)
        if not ids:
            raise UsageError(
                f"{option} {path} holds no episode ids",
                hint="a JSON list of ids, or an object with 'episode' entries (democli report's JSON)",
            )
    else:
        ids = [line.split("#", 1)[0].strip() for line in text.splitlines()]
        ids = [i for i in ids if i]
    seen: dict[str, None] = {}
    for i in ids:
        seen.setdefault(i, None)
    return list(seen)


def _json_ids(data: Any) -> list[str]:
    if isinstance(data, list) and all(isinstance(x, str) for x in data):
        return list(data)
    out: list[str] = []
    if isinstance(data, dict) and isinstance(data.get("episodes"), list):
        out += [e["id"] for e in data["episodes"] if isinstance(e, dict) and isinstance(e.get("id"), str)]

    def walk(node: Any) -> None:
        if isinstance(node, dict):
            for k, v in node.items():
                if k == "episode" and isinstance(v, str):
                    out.append(v)
                else:
                    walk(v)
        elif isinstance(node, list):
            for v in node:
                walk(v)

    walk(data)
    return out
