"""One case per rule code, one driver: inject a fault into an otherwise clean episode, validate,
and require exactly that finding — right code, episode, key and frames — and nothing else.

A case file ``tests/rules/<CODE>.py`` either names a synth fault kind (``FAULT``), whose
ground truth gives the expected finding, or defines ``inject(folder, episode) -> [expected]``
that damages the files itself. ``DEEP`` and ``MAX_MEMORY_MB`` set validate's options. A rule
that needs another input than a canonical folder (a LeRobot folder, a pair of datasets)
defines ``run(tmp_path) -> (report, expected)`` and builds both itself.
"""

from __future__ import annotations

import importlib.util
import shutil
from pathlib import Path

import pytest

from democli.checks import REGISTRY
from democli.pipeline import RunOptions
from democli.pipeline.validate import validate
from democli.synth import synthesize, write_one

CASES = Path(__file__).parent / "rules"
SEED = 3
TARGET = 1  # the episode that gets the fault; 0 and 2 stay clean


def load_case(code: str):
    spec = importlib.util.spec_from_file_location(f"rule_case_{code}", CASES / f"{code}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def base(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("rules") / "base"
    synthesize(out, episodes=3, seed=SEED, faults="none")
    return out


def test_every_rule_has_a_case():
    assert sorted(p.stem for p in CASES.glob("*.py")) == sorted(REGISTRY)


@pytest.mark.parametrize("code", sorted(REGISTRY))
def test_rule_case(code, base, tmp_path):
    case = load_case(code)
    if hasattr(case, "run"):
        report, expected = case.run(tmp_path)
        check_findings(code, report, expected, default_episode=None)
        return
    folder = tmp_path / "data"
    shutil.copytree(base, folder)
    episode = folder / f"episode_{TARGET:06d}.h5"
    if hasattr(case, "FAULT"):
        episode.unlink()
        truth = write_one(folder, SEED, TARGET, case.FAULT)
        expected = [
            {"code": truth["code"], "key": truth["key"], "frames": truth["frames"], "tolerance": truth["tolerance"]}
        ]
    else:
        expected = case.inject(folder, episode)
    run = RunOptions(workers=1, max_memory_mb=getattr(case, "MAX_MEMORY_MB", 4096), cache_dir=None)
    report = validate(folder, deep=getattr(case, "DEEP", False), run=run).report
    check_findings(code, report, expected, default_episode=episode.stem)


def check_findings(code: str, report: dict, expected: list[dict], default_episode: str | None) -> None:
    findings = list(report["findings"])
    for exp in expected:
        want_episode = exp.get("episode", default_episode)
        match = [
            f for f in findings if f["code"] == exp["code"] and f["episode"] == want_episode and f["key"] == exp["key"]
        ]
        assert match, f"{exp['code']} did not fire on {want_episode} {exp['key']}; found {findings}"
        got = match[0]
        if exp["frames"] is None:
            assert got["frames"] is None, got
        else:
            tol = exp.get("tolerance", 0)
            assert got["frames"] is not None and all(abs(a - b) <= tol for a, b in zip(got["frames"], exp["frames"])), (
                f"frames {got['frames']} differ from the injected {exp['frames']} (tolerance {tol})"
            )
        assert got["severity"] == REGISTRY[exp["code"]].severity
        findings.remove(got)
    assert findings == [], f"other findings fired besides {code}: {findings}"


# Dataset rules fold each episode's partial into one as results stream in, in whatever order
# the episodes finish: the findings must not depend on that order.
DATASET_PARTIALS = {
    "V201": [
        {"a": ([0.0, 1.0], [0.0, 2.0], 10), "b": ([1.0], [1.0], 10)},
        {"a": ([0.0, 0.5], [0.0, 1.5], 5), "b": ([1.0, 2.0], [1.0, 2.0], 5)},  # b changes width
        {"a": ([0.0, 3.0], [0.0, 3.0], 1)},
    ],
    "V202": [
        {"cam": ("d1", 10), "still": ("d2", 4), "moving": (None, 3)},
        {"cam": ("d1", 5), "still": ("d2", 2), "moving": ("d3", 3)},
        {"cam": ("d9", 5), "still": ("d2", 1)},
    ],
    "V203": [
        {"a": ([[0, 3], [1, 2]], [0, 3], 4), "b": ([[0, 1]], [0, 1], 2)},
        {"a": ([[0, 3]], [1, 2], 4), "b": ([[0, 1]], [0, 1], 3)},  # b changes width
        {"a": ([[0, 3], [1, 2]], [], 4)},
    ],  # 1, 2 equal but never vary
    "T111": [(9.0, 10.0), (9.2, 10.0), (9.1, 10.0), (10.0, 10.0)],
}
DATASET_EXPECTED = {
    "V201": [("a", "dimension 0 of a is 0 in every frame of every episode (16 frames)")],
    "V202": [("still", "still shows the same frame in every frame of every episode (7 frames)")],
    "V203": [("a", "dimensions 0, 3 of a are exactly equal in every frame of every episode")],
    "T111": [
        (
            "timestamps",
            "the data's median rate is 9.15 Hz over 4 episodes; the contract "
            "(and a LeRobot dataset's info.json fps) declares 10 Hz",
        )
    ],
}


@pytest.mark.parametrize("code", sorted(c for c, r in REGISTRY.items() if r.scope == "dataset"))
def test_dataset_rule_merge_is_order_independent(code):
    import itertools

    rule = REGISTRY[code]
    outcomes = set()
    for order in itertools.permutations(DATASET_PARTIALS[code]):
        merged = None
        for partial in order:
            merged = rule.merge(merged, partial)
        outcomes.add(tuple((f.key, f.message.split(":")[0]) for f in rule.finish(merged, None, rule.severity)))
    assert outcomes == {tuple(DATASET_EXPECTED[code])}
    assert list(rule.finish(None, None, rule.severity)) == []


def test_finite_median_is_numpys_median_bit_for_bit():
    import numpy as np

    from democli.checks.smoothing import finite_median

    rng = np.random.default_rng(0)
    for n in (1, 2, 3, 4, 299, 300):
        for scale in (1e-3, 1.0, 1e6):
            x = rng.normal(size=n) * scale
            assert finite_median(x) == float(np.median(x))
