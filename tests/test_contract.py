"""The contract: the reference form loads, bad ones are refused with file, line and field."""

from __future__ import annotations

import re

import pytest

from democli.contract import load_contract, parse_contract
from democli.errors import ContractError

from conftest import CONTRACT, SHARED_DATA

MINIMAL = """contract: mini
version: 0.1.0
control_hz: 10
observations:
  q: {shape: [7], dtype: float32, range: [-3, 3]}
actions:
  a: {shape: [2], dtype: float32}
"""


def test_reference_contract_loads_as_written():
    c = load_contract(CONTRACT)
    assert c.name == "tabletop-pick-place" and c.version == "1.0.0"
    assert c.control_hz == 10.0
    assert list(c.observations) == ["image_wrist", "image_external", "joint_positions", "ee_pose"]
    assert c.observations["ee_pose"].quaternion.start == 3
    assert c.actions["gripper"].kind == "binary"
    assert c.actions["delta_ee"].action_type == "delta"
    assert [str(p) for p in c.positions] == ["ee_pose[0:3]"]
    assert c.observations["image_wrist"].is_image and not c.observations["joint_positions"].is_image
    assert c.metadata_allowed["task_variant"] == ("pick_mug", "pick_block", "pick_bottle")
    assert c.split["group_by"] == "session_id"
    assert c.normalize_keys == {"gripper": "none"}


def test_reference_contract_matches_design_text():
    design = SHARED_DATA.parent / "DESIGN.md"
    if not design.exists():
        pytest.skip("DESIGN.md is not beside the clone")
    block = re.search(r"```yaml\n(.*?)```", design.read_text(), re.S).group(1)
    assert CONTRACT.read_text() == block


def test_hash_ignores_comments_and_spelling_of_defaults():
    a = parse_contract(MINIMAL)
    b = parse_contract("# a comment\n" + MINIMAL + "quality: {max_jerk: 50.0}\n")
    assert a.sha256 == b.sha256
    c = parse_contract(MINIMAL.replace("control_hz: 10", "control_hz: 20"))
    assert c.sha256 != a.sha256


def test_every_default_is_what_a_contract_that_leaves_it_out_gets():
    """contract.DEFAULTS is the one place a default is written: a contract that leaves each field
    out reads it from there, and so does a Contract built in code (the dataclasses' defaults)."""
    from democli.contract import DEFAULTS, AnnotationSpec, Contract, KeySpec, Quaternion, SuccessCriterion

    text = MINIMAL.replace("range: [-3, 3]}", "range: [-3, 3], quaternion: {slice: [0, 4]}}")
    parsed = parse_contract(text + "annotation: {success: {load: {stream: ft, min: 1.0}}}\n").to_dict()
    q = KeySpec("q", "observations", (7,), "float32", range=(-3.0, 3.0), quaternion=Quaternion(0, 4, "xyzw"))
    a = KeySpec("a", "actions", (2,), "float32")
    annotation = AnnotationSpec(success=SuccessCriterion(load=("ft", 0, 1.0)))
    built = Contract("mini", "0.1.0", 10.0, {"q": q}, {"a": a}, annotation=annotation).to_dict()
    # the loader fills these in; in code they are given (a Quaternion's order, a load's axis, split)
    not_dataclass_defaults = ("key.quaternion.order", "annotation.success.load.axis", "split.ratios", "split.seed")
    for d, paths in ((parsed, DEFAULTS), (built, [p for p in DEFAULTS if p not in not_dataclass_defaults])):
        d["key"] = d["observations"]["q"]
        for dotted in paths:
            value = d
            for part in dotted.split("."):
                value = value[part]
            default = DEFAULTS[dotted]
            assert value == (list(default) if isinstance(default, tuple) else default), dotted


def test_defaults_written_in_the_docs_and_the_help_are_the_defaults():
    """The annotation block's example in docs/annotations.md (it says "the defaults below apply")
    and the "else N" of annotate agreement's help and docs state contract.DEFAULTS' values."""
    import yaml
    from typer.testing import CliRunner

    from conftest import ROOT
    from democli.cli.app import app
    from democli.contract import DEFAULTS

    text = (ROOT / "docs" / "annotations.md").read_text(encoding="utf-8")
    block = text.split("## The contract's `annotation:` block", 1)[1].split("```yaml", 1)[1].split("```", 1)[0]
    example = yaml.safe_load(block)["annotation"]
    for field in ("min_agreement", "boundary_tolerance_frames", "subtasks"):
        assert example[field] == (list if field == "subtasks" else type(example[field]))(
            DEFAULTS[f"annotation.{field}"]
        ), field
    assert example["success"]["open_at_end"] == DEFAULTS["annotation.success.open_at_end"]
    helped = CliRunner().invoke(app, ["annotate", "agreement", "--help"], terminal_width=400).output
    for field in ("boundary_tolerance_frames", "min_agreement"):
        said = re.compile(rf"else {re.escape(str(DEFAULTS[f'annotation.{field}']))}(?![0-9.])")
        assert said.search(" ".join(helped.split())) and said.search(" ".join(text.split())), field


def test_normalised_form_round_trips():
    c = load_contract(CONTRACT)
    again = parse_contract(c.dump_yaml())
    assert again.sha256 == c.sha256
    assert again.to_dict() == c.to_dict()


@pytest.mark.parametrize(
    "text, line, needle",
    [
        (MINIMAL.replace("control_hz: 10", "control_hz: fast"), 3, "control_hz: expected a number, got a string"),
        (MINIMAL + "colour: blue\n", 8, "colour: unknown key 'colour'"),
        (MINIMAL.replace("dtype: float32, range", "dtype: float31, range"), 5, "observations.q.dtype: must be one of"),
        (MINIMAL.replace("{shape: [2], dtype: float32}", "{shape: [2], dtype: float32"), 8, "YAML syntax error"),
        (MINIMAL + "control_hz: 20\n", 8, "control_hz: duplicate key 'control_hz'"),
        (MINIMAL.replace("range: [-3, 3]", "range: [3, -3]"), 5, "range low 3.0 must be below high -3.0"),
        (MINIMAL + "rules: {X101: error}\n", 8, "rules.X101"),
        (
            MINIMAL.replace("contract: mini", "contract: 00-sample"),
            1,
            (
                "contract: '00-sample' is not a valid name: a contract name starts with a letter or '_' and holds letters, "
                "digits, '_', '.', '-' only"
            ),
        ),
        (
            MINIMAL.replace("range: [-3, 3]", "range: [[-3, 3], [0, 40]]"),
            5,
            "observations.q.range: range has 2 [low, high] pairs but the last dimension is 7",
        ),
        (
            MINIMAL.replace("range: [-3, 3]", "range: [[-3, 3], [0, 40], [1, 1], [0, 1], [0, 1], [0, 1], [0, 1]]"),
            5,
            "observations.q.range[2]: range low 1.0 must be below high 1.0",
        ),
        (
            MINIMAL.replace("range: [-3, 3]", "range: [[-3, 3], 5]"),
            5,
            "range must be [low, high], or one [low, high] per dimension",
        ),
        (MINIMAL + "quality: {position: ['nope[0:3]']}\n", 8, "'nope' is not a declared observation key"),
        (MINIMAL + "export: {state: [a]}\n", 8, "export.state[0]: 'a' is not a declared observation key"),
    ],
)
def test_bad_contracts_name_file_line_and_field(text, line, needle):
    with pytest.raises(ContractError) as exc:
        parse_contract(text, "my.yaml")
    assert str(exc.value).startswith(f"my.yaml:{line}: "), str(exc.value)
    assert needle in str(exc.value)


def test_missing_required_field():
    with pytest.raises(ContractError, match=r"my.yaml: version: required field is missing"):
        parse_contract(MINIMAL.replace("version: 0.1.0\n", ""), "my.yaml")


def test_alias_bomb_refused_quickly():
    bomb = "a: &a [x, x, x, x, x, x, x, x, x]\n"
    for i, name in enumerate("bcdefghij"):
        prev = "abcdefghij"[i]
        bomb += f"{name}: &{name} [" + ", ".join([f"*{prev}"] * 9) + "]\n"
    with pytest.raises(ContractError, match="alias bomb"):
        parse_contract(bomb, "bomb.yaml")


def test_not_utf8_and_huge_files(tmp_path):
    bad = tmp_path / "latin1.yaml"
    bad.write_bytes(MINIMAL.encode() + b"card: {owner: \xe9}\n")
    with pytest.raises(ContractError, match=r"latin1.yaml:8: not UTF-8 text"):
        load_contract(bad)
    huge = tmp_path / "huge.yaml"
    huge.write_bytes(b"#" * 2_000_000)
    with pytest.raises(ContractError, match="a contract is at most"):
        load_contract(huge)
    with pytest.raises(ContractError, match="no such file"):
        load_contract(tmp_path / "absent.yaml")


@pytest.mark.parametrize(
    "text, line, needle",
    [
        (MINIMAL + "card: !0 1\n", 8, "card: cannot read this value"),
        (MINIMAL + "card: !!python/object:os.system ls\n", 8, "could not determine a constructor"),
        ("? [a, b]\n: 1\n", 1, "mapping keys must be plain scalars"),
    ],
)
def test_tags_and_complex_keys_are_refused_not_constructed(text, line, needle):
    with pytest.raises(ContractError) as exc:
        parse_contract(text, "t.yaml")
    assert str(exc.value).startswith(f"t.yaml:{line}: ") and needle in str(exc.value)


PER_DIM = MINIMAL.replace("range: [-3, 3]", "range: [[-3, 3], [0, 40], [-1, 1], [-1, 1], [-1, 1], [-1, 1], [-2, 2]]")


def test_range_may_be_one_pair_per_dimension():
    c = parse_contract(PER_DIM)
    q = c.observations["q"]
    assert q.ranges[1] == (0.0, 40.0) and q.range == (-3.0, 40.0)  # the envelope, for readers of one pair
    again = parse_contract(c.dump_yaml())
    assert again.to_dict() == c.to_dict() and again.sha256 == c.sha256
    assert c.sha256 != parse_contract(MINIMAL).sha256
    scalar = parse_contract(MINIMAL).observations["q"]
    assert scalar.range == (-3.0, 3.0) and scalar.ranges is None
    assert parse_contract(MINIMAL).to_dict()["observations"]["q"]["range"] == [-3.0, 3.0]  # old hashes unchanged


def test_validate_judges_each_dimension_by_its_own_range(tmp_path):
    """A gripper at 35 inside [0, 40] passes; a joint at 2.5 outside its own [-2, 2] is V102 naming dimension 6,
    though 2.5 is inside the key's envelope."""
    import numpy as np

    from democli.checks.values import out_of_range, saturation
    from democli.checks.view import EpisodeView
    from democli.formats.episode import ArrayInfo, Episode, EpisodeRef

    values = np.zeros((10, 7))
    values[:, 1] = 35.0
    values[4, 6] = 2.5
    values[:, 0] = 3.0  # at dimension 0's high bound in every frame: clipped

    class Ep(Episode):
        def read(self, path):
            return values

    ep = Ep(EpisodeRef("e", "e.h5"), arrays={"observations/q": ArrayInfo((10, 7), "float32")})
    view = EpisodeView(ep, parse_contract(PER_DIM))
    hits = list(out_of_range(view))
    assert [(h.key, h.frames) for h in hits] == [("observations/q", (4, 4))]
    assert "dimension 6;" in hits[0].message and "[-2, 2] (its per-dimension range)" in hits[0].message
    sat = list(saturation(view))
    assert len(sat) == 1 and "in dimension 0 " in sat[0].message and "dimensions 0 over" in sat[0].message
