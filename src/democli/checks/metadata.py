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
            yield Hit(f"metadata/{field}", f"metadata {field} is {md[field]!r}; allowed: "
                                           f"{', '.join(map(str, allowed))}")
