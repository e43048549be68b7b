"""Every rule, registered on import; `run_rules` applies them to one episode.

Rule modules import numpy inside their functions: listing the rules (`democli rules`, the
registry) must not pay for numpy, the readers or the contract parser (tests/test_startup.py).
"""

from __future__ import annotations

import importlib
import pkgutil

from democli.checks.base import REGISTRY, Finding, Rule, Selection, emit, parse_codes

# Every rule module registers its rules on import; helpers (base, view, smoothing) register none.
for _module in sorted(m.name for m in pkgutil.iter_modules(__path__)):
    importlib.import_module(f"democli.checks.{_module}")
from democli.checks.view import EpisodeView  # noqa: E402  (after the rules have registered)

# Structural faults that make every other rule meaningless for the episode.
STOP_AFTER = ("F102",)


def episode_rules(deep: bool) -> list[Rule]:
    return [r for code, r in sorted(REGISTRY.items()) if r.scope == "episode" and (deep or not r.pixels)]


def dataset_rules() -> list[Rule]:
    return [r for code, r in sorted(REGISTRY.items()) if r.scope == "dataset"]


def run_rules(view: EpisodeView) -> tuple[list[Finding], dict[str, object]]:
    """All per-episode findings (default severities) and each dataset rule's partial result."""
    findings: list[Finding] = []
    if getattr(
        view.episode, "blocked_whole", False
    ):  # the episode is an HDF5 external link: nothing was read, F103 says so
        for r in episode_rules(view.deep):
            if r.code == "F103":
                findings.extend(Finding(r.code, r.severity, view.id, h.key, h.frames, h.message) for h in r.func(view))
        return findings, {}
    for r in episode_rules(view.deep):
        hits = list(r.func(view))
        findings.extend(Finding(r.code, r.severity, view.id, h.key, h.frames, h.message) for h in hits)
        if hits and r.code in STOP_AFTER:
            return findings, {}
    partials = {r.code: r.func(view) for r in dataset_rules()}
    return findings, partials


def merge_partials(merged: dict[str, object], partials: dict[str, object]) -> None:
    """Fold one episode's dataset-rule partials into ``merged`` (code -> merged partial)."""
    for code, partial in partials.items():
        merged[code] = REGISTRY[code].merge(merged.get(code), partial)


def finish_dataset(merged: dict[str, object], contract) -> list[Finding]:
    out: list[Finding] = []
    for r in dataset_rules():
        out.extend(r.finish(merged.get(r.code), contract, r.severity))
    return out


__all__ = [
    "REGISTRY",
    "Finding",
    "Rule",
    "Selection",
    "emit",
    "parse_codes",
    "EpisodeView",
    "run_rules",
    "finish_dataset",
    "merge_partials",
    "episode_rules",
    "dataset_rules",
]
