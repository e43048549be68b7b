"""Rules: registered units with a stable code, a dotted name, a default severity and a rationale.

A rule's docstring is its documentation (`democli rules CODE`, docs/rules.md): a summary
line, why it matters, and a short "Bad: ... / Good: ..." example. Adding a rule is one
decorated function in the family's module plus its case file tests/rules/<CODE>.py.
Rules a stage computes itself (F106, F108, Q2xx, Q3xx) are ``framework_rule``s: defined here
like the others, emitted only through ``emit(code, ...)``, so the contract's ``rules:`` and
--select/--ignore apply to them in every stage's report. Per-episode rules
are pure functions of an EpisodeView; dataset-level rules are a map (``partial``) over
episodes, a ``merge`` that folds each partial into one as results stream in (so the driver
never holds one per episode; it must not depend on the order) and a ``finish`` on the result.
"""

from __future__ import annotations

import inspect
import re
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Callable, Iterable, Iterator

if TYPE_CHECKING:
    import numpy as np

SEVERITY_ORDER = {"info": 0, "warning": 1, "error": 2}
MAX_RUNS = 10  # findings per code, key and episode before the rest are folded into one count
CODE_RE = re.compile(r"^[FSVTMQCP][0-9]{3}$")


@dataclass(frozen=True)
class Finding:
    code: str
    severity: str
    episode: str | None
    key: str | None
    frames: tuple[int, int] | None
    message: str

    def to_dict(self) -> dict[str, Any]:
        return {
            "code": self.code,
            "severity": self.severity,
            "episode": self.episode,
            "key": self.key,
            "frames": list(self.frames) if self.frames is not None else None,
            "message": self.message,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "Finding":
        frames = tuple(d["frames"]) if d.get("frames") is not None else None
        return cls(d["code"], d["severity"], d.get("episode"), d.get("key"), frames, d["message"])

    def sort_key(self) -> tuple:
        return (
            self.episode is None,
            self.episode or "",
            self.code,
            self.key or "",
            self.frames or (-1, -1),
            self.message,
        )


@dataclass(frozen=True)
class Rule:
    code: str
    name: str
    severity: str
    func: Callable[..., Any]
    scope: str = "episode"  # "episode" | "dataset" | "framework" (emitted by the pipeline itself)
    pixels: bool = False  # needs image pixels: runs only with --deep
    finish: Callable[..., Any] | None = None
    merge: Callable[[Any, Any], Any] | None = None

    @property
    def summary(self) -> str:
        """The docstring's first paragraph on one line, without the ````code```` markup."""
        return plain(" ".join(self.doc.split("\n\n", 1)[0].split()))

    @property
    def doc(self) -> str:
        return inspect.cleandoc(self.func.__doc__ or "")

    def finding(
        self, message: str, *, episode: str | None = None, key: str | None = None, frames: tuple[int, int] | None = None
    ) -> dict[str, Any]:
        """This rule's finding (DESIGN §5's keys) at its registered severity; the stage's
        Selection then applies the contract's ``rules:`` and --select/--ignore."""
        return Finding(self.code, self.severity, episode, key, frames, message).to_dict()


def plain(text: str) -> str:
    """Text without reStructuredText's ````code```` markup (for terminals and tables)."""
    return text.replace("``", "")


REGISTRY: dict[str, Rule] = {}
_NAMES: set[str] = set()


def _register(rule: Rule) -> None:
    if not CODE_RE.match(rule.code):
        raise ValueError(f"bad rule code {rule.code!r}")
    if rule.code in REGISTRY or rule.name in _NAMES:
        raise ValueError(f"rule {rule.code} / {rule.name} registered twice")
    if rule.severity not in SEVERITY_ORDER:
        raise ValueError(f"rule {rule.code}: bad severity {rule.severity!r}")
    if not rule.doc:
        raise ValueError(f"rule {rule.code} has no docstring")
    REGISTRY[rule.code] = rule
    _NAMES.add(rule.name)


def emit(
    code: str,
    message: str,
    *,
    episode: str | None = None,
    key: str | None = None,
    frames: tuple[int, int] | None = None,
) -> dict[str, Any]:
    """A finding of the registered rule ``code``: the one way a stage makes a finding."""
    return REGISTRY[code].finding(message, episode=episode, key=key, frames=frames)


def rule(code: str, name: str, severity: str, *, pixels: bool = False):
    """Register a per-episode rule: ``func(view) -> Iterable[Hit]``."""

    def wrap(func):
        _register(Rule(code, name, severity, func, "episode", pixels))
        return func

    return wrap


def framework_rule(code: str, name: str, severity: str):
    """Register a rule the pipeline emits itself (a file that would not open, a worker that died)."""

    def wrap(func):
        _register(Rule(code, name, severity, func, "framework"))
        return func

    return wrap


def dataset_rule(code: str, name: str, severity: str, *, merge: Callable[[Any, Any], Any], finish: Callable[..., Any]):
    """Register a dataset-level rule: ``func(view) -> partial`` per episode,
    ``merge(merged or None, partial) -> merged`` and ``finish(merged or None, contract, severity)``."""

    def wrap(func):
        _register(Rule(code, name, severity, func, "dataset", False, finish, merge))
        return func

    return wrap


@dataclass(frozen=True)
class Hit:
    """What a rule function reports; the driver adds code, severity and episode."""

    key: str | None
    message: str
    frames: tuple[int, int] | None = None


def runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """Inclusive [first, last] index pairs of the True runs in a 1-D mask."""
    import numpy as np

    mask = np.asarray(mask, dtype=bool)
    if not mask.any():
        return []
    padded = np.concatenate(([False], mask, [False]))
    edges = np.flatnonzero(padded[1:] != padded[:-1])
    return [(int(a), int(b) - 1) for a, b in zip(edges[::2], edges[1::2])]


def run_hits(key: str | None, mask: np.ndarray, describe: Callable[[int, int], str]) -> Iterator[Hit]:
    """One hit per contiguous run, at most MAX_RUNS, then one hit counting the rest."""
    found = runs(mask)
    for a, b in found[:MAX_RUNS]:
        yield Hit(key, describe(a, b), (a, b))
    rest = found[MAX_RUNS:]
    if rest:
        frames = sum(b - a + 1 for a, b in rest)
        yield Hit(
            key,
            f"{len(rest)} more runs like the above ({frames} frames) between frames {rest[0][0]} and {rest[-1][1]}",
            (rest[0][0], rest[-1][1]),
        )


def frames_text(a: int, b: int) -> str:
    return f"frame {a}" if a == b else f"frames {a}-{b}"


@dataclass
class Selection:
    """Which rules are on and at what severity, after --select/--ignore and the contract's rules:."""

    select: tuple[str, ...] = ()
    ignore: tuple[str, ...] = ()
    overrides: dict[str, str] = field(default_factory=dict)

    def _matches(self, code: str, patterns: tuple[str, ...]) -> bool:
        return any(code.startswith(p) for p in patterns)

    def severity(self, code: str) -> str | None:
        """The effective severity, or None when the rule is off."""
        if self.select and not self._matches(code, self.select):
            return None
        if self._matches(code, self.ignore):
            return None
        sev = self.overrides.get(code, REGISTRY[code].severity)
        return None if sev == "off" else sev

    def keep(self, findings: Iterable[dict[str, Any]]) -> list[dict[str, Any]]:
        """Finding dicts that stay on, at their effective severity, in the order given."""
        out = []
        for f in findings:
            sev = self.severity(f["code"])
            if sev is not None:
                out.append(f if sev == f["severity"] else {**f, "severity": sev})
        return out

    def apply(self, findings: Iterable[Finding]) -> list[Finding]:
        out = []
        for f in findings:
            sev = self.severity(f.code)
            if sev is not None:
                out.append(f if sev == f.severity else Finding(f.code, sev, f.episode, f.key, f.frames, f.message))
        return sorted(out, key=Finding.sort_key)


def parse_codes(text: str | None, option: str) -> tuple[str, ...]:
    """Parse ``--select V1,T101``: codes or prefixes of codes (a family letter, V1)."""
    from democli.errors import UsageError

    if not text:
        return ()
    out = []
    for part in text.split(","):
        part = part.strip().upper()
        if not part:
            continue
        if not re.match(r"^[FSVTMQCP][0-9]{0,3}$", part):
            raise UsageError(
                f"{option}: {part!r} is not a rule code or prefix (like V101, V1 or T)",
                hint="democli rules lists the codes",
            )
        if len(part) == 4 and part not in REGISTRY:
            raise UsageError(f"{option}: no rule {part}", hint="democli rules lists the codes")
        out.append(part)
    return tuple(out)
