"""The everyday terminal surface: rule explanations, finding lines, counts that agree, hints."""

from __future__ import annotations

from typer.testing import CliRunner

from democli.cli.app import app

runner = CliRunner()


def invoke(*args):
    return runner.invoke(app, [str(a) for a in args])


def test_rules_code_explains_what_why_thresholds_example_and_silencing():
    r = invoke("rules", "v103")
    assert r.exit_code == 0
    assert r.output == (
        "V103 values.saturation (default severity warning, episode rule)\n"
        "\n"
        "A continuous key sits at a bound of its range for more than quality.saturation_fraction\n"
        "of an episode's samples in some dimension: the signal was clipped.\n"
        "\n"
        "With a per-dimension range each dimension is judged against its own bounds.\n"
        "A teleoperation device at its limit, or a controller clamping commands, hides the\n"
        "operator's intent. Binary and discrete keys (grippers) are never \"saturated\".\n"
        "\n"
        "Thresholds: contract quality.saturation_fraction.\n"
        "Example: tests/rules/V103.py holds an episode that fails this rule and one that passes.\n"
        "Silence: in the contract, rules: {V103: off} (or another severity: error, warning, info);\n"
        "  for one run, --ignore V103 (or --select to keep only some codes).\n")


def test_rules_code_keeps_the_docstrings_own_example():
    out = invoke("rules", "Q202").output
    assert "Bad: task_variant=pick_mug,object_id=mug_2 holds 3 episodes with min_per_cell: 10.\n" in out
    assert "Example:" not in out
    assert "Thresholds: contract coverage.axes, contract coverage.min_per_cell.\n" in out


def test_rules_list_prints_whole_summaries_without_markup():
    from democli.checks import REGISTRY

    lines = invoke("rules").output.splitlines()
    assert len(lines) == len(REGISTRY)
    assert not any("``" in line for line in lines)
    c102 = next(line for line in lines if line.startswith("C102"))
    assert c102.endswith("quality.cameras.video_tolerance_s (1e-4 s, lerobot's tolerance_s default): "
                         "the check lerobot runs when it decodes.")
    # a summary is the docstring's first paragraph, whole: it ends a sentence
    assert all(r.summary.endswith((".", ")", ":")) for r in REGISTRY.values()), \
        [c for c, r in REGISTRY.items() if not r.summary.endswith((".", ")", ":"))]


def test_rules_unknown_code():
    r = invoke("rules", "V199")
    assert r.exit_code == 2
    assert r.output == "Error: no rule V199\n  democli rules lists the codes\n"
