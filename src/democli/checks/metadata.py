"""M1xx: the episode's metadata — present, JSON, with the required fields and allowed values."""

from __future__ import annotations

from democli.checks.base import Hit, rule
from democli.checks.view import EpisodeView


@rule("M101", "metadata.invalid", "error")
def invalid(view: EpisodeView):
    """The episode has no metadata, or it is not a JSON object.

    Metadata (task, operator, session, success) drives splits, filters and the dataset
    card; an episode without it cannot be placed. Stored as the root attribute
    ``metadata`` holding a JSON string.
    """
    _, error = view.metadata
    if error:
        yield Hit("metadata", error)


@rule("M102", "metadata.required_missing", "error")
def required_missing(view: EpisodeView):
    """A field listed in the contract's ``metadata.required`` is missing or null."""
    md, _ = view.metadata
    if md is None:
        return
    for field in view.contract.metadata_required:
        if md.get(field) is None:
            yield Hit(f"metadata/{field}", f"required metadata field {field!r} is missing")


@rule("M103", "metadata.not_allowed", "error")
def not_allowed(view: EpisodeView):
    """A metadata field has a value outside the contract's ``metadata.allowed`` list.

    Bad: ``task_variant: pick_cup`` when the contract allows pick_mug, pick_block and
    pick_bottle — a typo that would silently create a new stratum.
    """
    md, _ = view.metadata
    if md is None:
        return
    for field, allowed in sorted(view.contract.metadata_allowed.items()):
        if field in md and md[field] is not None and md[field] not in allowed:
            yield Hit(
                f"metadata/{field}", f"metadata {field} is {md[field]!r}; allowed: {', '.join(map(str, allowed))}"
            )


SUCCESS_TEXT = {"true": True, "false": False}


@rule("M104", "metadata.success_not_boolean", "warning")
def success_not_boolean(view: EpisodeView):
    """The metadata's ``success`` is neither true, false nor null.

    Success is three-valued: ``true``, ``false`` or ``null`` (unknown). A string ("True", "null"),
    a number (1, 0) or anything else is read as **unknown** by filter, split and the exports, never
    as a failure — write a JSON boolean, or null when nobody knows. A missing ``success`` is
    unknown too (M102 flags it only when the contract requires it).
    """
    md, _ = view.metadata
    if md is None or "success" not in md:
        return
    value = md["success"]
    if value is None or isinstance(value, bool):
        return
    hint = ""
    if isinstance(value, str) and value.strip().lower() in SUCCESS_TEXT:
        hint = f"; write {value.strip().lower()} without quotes"
    yield Hit("metadata/success", f"metadata success is {value!r}, not true, false or null; read as unknown{hint}")
