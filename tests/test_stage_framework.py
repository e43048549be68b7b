"""What every stage shares: the output check, the rule selection, the run options, F106 from a
worker's limit. One behaviour, asserted on every stage that has it."""

from __future__ import annotations

import json
import os
import shutil

import pytest
from typer.testing import CliRunner

from democli.cli.app import app

SPLIT_ARGS = ["--group-by", "", "--ratios", "train=0.5,val=0.25,test=0.25"]
LABEL_STUDIO = os.path.join(os.path.dirname(__file__), "annotate_data", "label_studio_export.json")


def invoke(*argv, env=None):
    return CliRunner().invoke(app, [str(a) for a in argv], env=env)


@pytest.fixture(scope="module")
def chain(tmp_path_factory, clean_sample):
    """raw (5 episodes, episode_000004 an exact copy of episode_000002) -> v1 (validate) -> v2 (split)."""
    root = tmp_path_factory.mktemp("chain")
    raw = root / "raw"
    raw.mkdir()
    shutil.copy(clean_sample / "contract.yaml", raw)
    for i in range(4):
        shutil.copy(clean_sample / f"episode_{i:06d}.h5", raw)
    shutil.copy(clean_sample / "episode_000002.h5", raw / "episode_000004.h5")
    assert invoke("validate", raw, "-o", root / "v1", "-j", "0").exit_code == 0
    r = invoke("split", root / "v1", *SPLIT_ARGS, "-o", root / "v2", "-j", "0")
    assert r.exit_code == 0, r.output
    return root


def listing(folder):
    return sorted((p.relative_to(folder).as_posix(), p.stat().st_mtime_ns) for p in folder.rglob("*"))


# stage -> (input name in the chain, argv after the input, -o given as a file name or not)
WRITERS = {
    "validate": ("raw", [], None),
    "clean": ("v2", [], None),
    "dedup": ("v2", [], None),
    "filter": ("v2", [], None),
    "split": ("v2", SPLIT_ARGS, None),
    "normalize": ("v2", [], None),
    "export": ("v2", ["--to", "lerobot"], None),
    "annotate auto": ("v2", [], None),
    "annotate export": ("v2", ["--label-studio", "--no-video"], None),
    "annotate import": ("v2", [LABEL_STUDIO], None),
    "merge": ("v2", ["{v1}"], None),
    "append": ("v2", ["{raw}"], None),
    "probe": ("v2", ["--epochs", "1"], None),
    "report": ("v2", [], "report.html"),
    "show": ("v2", ["episode_000000"], "sheet.png"),
}


def writer_argv(chain, stage, out):
    name, extra, _ = WRITERS[stage]
    return [*stage.split(), chain / name, *[a.format(raw=chain / "raw", v1=chain / "v1") for a in extra], "-o", out]


@pytest.mark.parametrize("stage", sorted(WRITERS))
@pytest.mark.parametrize("where", ["equal", "inside"])
def test_an_output_in_the_input_is_refused_and_nothing_is_written(chain, stage, where):
    name, _, filename = WRITERS[stage]
    inp = chain / name
    if where == "equal" and filename is not None:
        pytest.skip("a file output cannot be the input folder itself")
    out = inp if where == "equal" else inp / "sub" / (filename or "out")
    before = listing(chain)
    r = invoke(*writer_argv(chain, stage, out), "--force")
    assert r.exit_code == 2, r.output
    assert "is inside the input" in r.output and "Traceback" not in r.output
    assert listing(chain) == before


@pytest.mark.parametrize("where", ["equal", "inside"])
def test_an_output_in_merges_second_input_is_refused_and_nothing_is_written(chain, tmp_path, where):
    # merge's other inputs are opened and checked by the runner exactly like IN
    other = tmp_path / "other"
    shutil.copytree(chain / "v2", other, symlinks=True)
    (tmp_path / "v1").symlink_to(chain / "v1")
    out = other if where == "equal" else other / "sub" / "out"
    before = listing(tmp_path)
    r = invoke("merge", chain / "v2", other, "-o", out, "--force")
    assert r.exit_code == 2, r.output
    assert f"-o {out} is inside the input {other}" in r.output and "Traceback" not in r.output
    assert listing(tmp_path) == before


def test_an_output_through_a_symlink_into_the_input_is_refused(chain, tmp_path):
    (tmp_path / "alias").symlink_to(chain / "v2")
    before = listing(chain)
    r = invoke("normalize", chain / "v2", "-o", tmp_path / "alias" / "sub", "-j", "0")
    assert r.exit_code == 2 and "is inside the input" in r.output, r.output
    assert listing(chain) == before


@pytest.mark.parametrize("stage", ["clean", "filter", "normalize", "split"])
def test_replacing_a_version_the_input_descends_from_is_refused(chain, stage):
    before = listing(chain)
    argv = [stage, chain / "v2", *(SPLIT_ARGS if stage == "split" else []), "-o", chain / "v1", "--force", "-j", "0"]
    r = invoke(*argv)
    assert r.exit_code == 2, r.output
    assert "v1, a version" in r.output and "lineage" in r.output
    assert listing(chain) == before
    r = invoke("log", chain / "v2")
    assert r.exit_code == 0, r.output


@pytest.mark.parametrize("stage", ["validate", "dedup", "filter", "split", "normalize", "clean"])
def test_a_report_file_inside_the_input_is_refused(chain, stage):
    before = listing(chain)
    r = invoke(
        stage,
        chain / "v2",
        *(SPLIT_ARGS if stage == "split" else []),
        "-j",
        "0",
        "--report-file",
        chain / "v2" / "report.json",
    )
    assert r.exit_code == 2 and "--report-file" in r.output, r.output
    assert listing(chain) == before


@pytest.mark.parametrize("stage", ["validate", "dedup", "filter", "split", "normalize", "export", "report", "probe"])
def test_negative_workers_are_refused(chain, tmp_path, stage):
    argv = {"split": SPLIT_ARGS, "export": ["--to", "lerobot", "-o", tmp_path / "e"]}.get(stage, [])
    r = invoke(stage, chain / "v2", *argv, "--workers", "-1")
    assert r.exit_code == 2 and "--workers must be 0" in r.output, r.output
    assert not (tmp_path / "e").exists()


def test_every_stage_takes_the_same_run_options():
    import typer

    from democli.cli import common

    # The commands as the user gets them: each stage that maps over episodes has every run option.
    wanted = set(common._RUN_PARAMS) - {"no_cache"}
    root = typer.main.get_command(app)
    for path in (
        "validate",
        "clean",
        "dedup",
        "filter",
        "split",
        "normalize",
        "export",
        "append",
        "report",
        "probe",
        "annotate auto",
        "annotate export",
    ):
        cmd = root
        for part in path.split():
            cmd = cmd.commands[part]
        params = {p.name for p in cmd.params}
        assert wanted <= params, (path, wanted - params)


def exact_duplicate_findings(chain, *extra):
    r = invoke("dedup", chain / "raw", "-j", "0", "--report-format", "json", *extra)
    assert r.exit_code in (0, 1), r.output
    return [f["code"] for f in json.loads(r.stdout)["findings"]]


def test_dedup_findings_follow_ignore_and_the_contracts_rules(chain, tmp_path):
    assert exact_duplicate_findings(chain) == ["Q301"]
    assert exact_duplicate_findings(chain, "--ignore", "Q301") == []
    assert exact_duplicate_findings(chain, "--select", "F") == []
    contract = tmp_path / "contract.yaml"
    contract.write_text((chain / "raw" / "contract.yaml").read_text().replace("\nrules: {}", "\nrules: {Q301: off}"))
    assert exact_duplicate_findings(chain, "--contract", contract) == []
    contract.write_text((chain / "raw" / "contract.yaml").read_text().replace("\nrules: {}", "\nrules: {Q301: error}"))
    r = invoke("dedup", chain / "raw", "-j", "0", "--report-format", "json", "--contract", contract)
    assert r.exit_code == 1  # the contract made it an error: a report-only run fails
    assert [f["severity"] for f in json.loads(r.stdout)["findings"]] == ["error"]


# -- a worker that never finishes: F106 at the contract's severity ---------------------------------

TIMED = {
    "validate": [],
    "dedup": [],
    "filter": [],
    "split": SPLIT_ARGS,
    "normalize": ["--all-episodes"],
    "annotate auto": [],
    "probe": ["--epochs", "1"],
}
NO_CACHE = {"probe"}  # stages that never use the result cache (no --no-cache)
# The episode each stage reads last, and its item number: episode_000004, the fifth, except for
# probe, which reads the train and val episodes only (episode_000004 is v2's test episode).
LAST_READ = {"probe": ("episode_000003", 4)}


def last_read(stage):
    return LAST_READ.get(stage, ("episode_000004", 5))


def variants(version, root):
    """The version's contract with F106 at warning, and with F106 off."""
    text = (version / "contract.yaml").read_text()
    contract, off = root / "contract.yaml", root / "off.yaml"
    contract.write_text(text.replace("\nrules: {}", "\nrules: {F106: warning}"))
    off.write_text(text.replace("\nrules: {}", "\nrules: {F106: off}"))
    return contract, off


@pytest.fixture(scope="module")
def stuck(chain, tmp_path_factory):
    """A copy of v2 whose last episode read the worker never answers: DEMOCLI_STOP_AT=worker-item:N makes
    the one worker stop itself on its N-th item (last_read), until the time limit ends it (an event, not a race)."""
    root = tmp_path_factory.mktemp("stuck")
    version = root / "v2"
    shutil.copytree(chain / "v2", version, symlinks=True)
    (root / "v1").symlink_to(chain / "v1")
    return version, *variants(version, root)


def refused_copy(chain, tmp_path_factory, broken):
    """A copy of v2 whose episode ``broken`` is a link out of it to a file the manifest does not
    vouch for: every stage refuses to read it, a worker failure (F106) at once."""
    root = tmp_path_factory.mktemp("refused")
    version = root / "v2"
    shutil.copytree(chain / "v2", version, symlinks=True)
    (root / "v1").symlink_to(chain / "v1")
    outside = root / "outside.h5"
    shutil.copy(chain / "raw" / "episode_000001.h5", outside)
    episode = version / "episodes" / f"{broken}.h5"
    episode.unlink()
    episode.symlink_to(os.path.relpath(outside, episode.parent))
    return version, *variants(version, root)


@pytest.fixture(scope="module")
def refused(chain, tmp_path_factory):
    """v2 with its last episode, episode_000004, refused."""
    return refused_copy(chain, tmp_path_factory, "episode_000004")


@pytest.fixture(scope="module")
def refused_train(chain, tmp_path_factory):
    """v2 with the last train episode, episode_000003, refused (for the probe, which reads train and val)."""
    return refused_copy(chain, tmp_path_factory, "episode_000003")


def f106(stage, version, *extra, env=None):
    cache = [] if stage in NO_CACHE else ["--no-cache"]
    r = invoke(*stage.split(), version, *TIMED[stage], *cache, "--report-format", "json", *extra, env=env)
    assert r.exit_code in (0, 1), r.output
    return [(f["code"], f["severity"], f["episode"]) for f in json.loads(r.stdout)["findings"] if f["code"] == "F106"]


@pytest.mark.parametrize("stage", sorted(TIMED))
def test_a_worker_failure_is_f106_at_the_contracts_severity_and_can_be_silenced(request, stage):
    broken, _ = last_read(stage)
    version, contract, off = request.getfixturevalue("refused_train" if stage == "probe" else "refused")
    assert f106(stage, version, "-j", "0") == [("F106", "error", broken)]
    assert f106(stage, version, "-j", "0", "--contract", contract, "--new-contract") == [("F106", "warning", broken)]
    assert f106(stage, version, "-j", "0", "--contract", off, "--new-contract") == []
    assert f106(stage, version, "-j", "0", "--ignore", "F106") == []
    assert f106(stage, version, "-j", "0", "--select", "F1") == [("F106", "error", broken)]


@pytest.mark.parametrize("stage", sorted(TIMED))
def test_a_timeout_is_f106_at_the_contracts_severity(stuck, stage):
    # The limit is generous for a real episode (a few hundred ms here); only the stopped worker trips it.
    version, contract, _ = stuck
    broken, item = last_read(stage)
    stop = {"DEMOCLI_STOP_AT": f"worker-item:{item}"}
    assert f106(stage, version, "-j", "1", "--timeout", "8", "--contract", contract, "--new-contract", env=stop) == [
        ("F106", "warning", broken)
    ]


def report_f106(version, *extra):
    """The report of a version: its stage report's F106 (the warnings it prints) and the document's unreadable."""
    r = invoke("report", version, "-j", "0", "--report-format", "json", *extra)
    assert r.exit_code == 0, r.output
    warned = [line.split()[1] for line in r.stderr.splitlines() if line.startswith("warning:")]
    unreadable = [u["episode"] for u in json.loads(r.stdout)["summary"]["unreadable"]]
    return warned, unreadable


def test_the_reports_unreadable_episode_is_f106_at_the_contracts_severity_and_can_be_silenced(refused):
    from democli.pipeline import RunOptions
    from democli.pipeline.report import report

    version, contract, off = refused
    result = report(version, run=RunOptions(workers=0))
    assert [(f["code"], f["severity"], f["episode"]) for f in result.report["findings"]] == [
        ("F106", "error", "episode_000004")
    ]
    assert "left out of the report" in result.report["findings"][0]["message"]
    assert result.report["episodes"]["checked"] == 5
    result = report(version, contract=contract, new_contract=True, run=RunOptions(workers=0))
    assert [f["severity"] for f in result.report["findings"]] == ["warning"]
    # the warning follows the selection; the document lists the episode it could not read either way
    assert report_f106(version) == (["episode_000004"], ["episode_000004"])
    assert report_f106(version, "--ignore", "F106") == ([], ["episode_000004"])
    assert report_f106(version, "--contract", off, "--new-contract") == ([], ["episode_000004"])


def test_rules_code_prints_the_whole_documentation_with_its_example():
    from democli.checks import REGISTRY
    from democli.checks.base import plain

    r = invoke("rules", "q301")
    assert r.exit_code == 0, r.output
    assert r.output.startswith("Q301 duplicates.exact (default severity warning, framework rule)\n")
    assert plain(REGISTRY["Q301"].doc) in r.output and "Bad:" in r.output and "Good:" in r.output
    r = invoke("rules", "Q999")
    assert r.exit_code == 2 and "no rule Q999" in r.output


def test_every_stage_computed_rule_has_a_bad_and_good_example():
    from democli.checks import REGISTRY

    # Computed by a stage rather than by a rule function over one episode.
    stage_rules = [
        r for r in REGISTRY.values() if r.scope == "framework" and r.code[0] == "Q" or r.code in ("F106", "F108")
    ]
    assert {r.code for r in stage_rules} == {"F106", "F108", "Q201", "Q202", "Q210", "Q301", "Q302", "Q303", "Q304"}
    for r in stage_rules:
        assert "\nBad: " in r.doc and "\nGood: " in r.doc, r.code


def test_dedup_of_a_split_version_reports_leakage_across_splits(chain):
    # episode_000004 copies episode_000002; v2's splits.json decides whether that is leakage.
    splits = json.loads((chain / "v2" / "splits.json").read_text())["episodes"]
    r = invoke("dedup", chain / "v2", "-j", "0", "--report-format", "json")
    assert r.exit_code in (0, 1), r.output
    (finding,) = json.loads(r.stdout)["findings"]
    leaked = splits["episode_000002"] != splits["episode_000004"]
    assert finding["code"] == ("Q303" if leaked else "Q301") and finding["episode"] == "episode_000004"
    if leaked:
        assert splits["episode_000002"] in finding["message"] and splits["episode_000004"] in finding["message"]


# -- a stage is one module: a toy stage gets everything else from the runner -----------------------

from democli.stages.base import Outcome, Removal, Stage, StageContext, episode_view  # noqa: E402

BROKEN = "episode_000003"  # the toy map raises for this one


def toy_frames(ctx, ref):
    """The toy stage's per-episode function (module-level: a worker imports it)."""
    if ref.id == BROKEN:
        raise ValueError("the toy stage cannot read this one")
    with episode_view(ctx, ref) as view:
        return {"id": ref.id, "frames": view.episode.arrays["timestamps"].frames}


class ToyStage(Stage):
    """Counts frames; drops the episodes with an odd number in their id (reason "odd")."""

    name = "toy"
    removes = True
    unread = "not counted"
    map = toy_frames

    def __init__(self, sidecar=None):
        self.sidecar = sidecar if sidecar is not None else {"note": "toy"}

    def context(self, setup):
        return StageContext(str(setup.inp.root), setup.contract)

    def reduce(self, setup, results):
        results = list(results)
        odd = [Removal(r["id"], "odd", "an odd id") for r in results if int(r["id"][-1]) % 2]
        frames = {r["id"]: r["frames"] for r in results if "frames" in r}
        return Outcome(
            len(results),
            list(setup.unread),
            sections={"toy": {"frames": frames}},
            removals=odd,
            sidecars={"toy.json": self.sidecar},
            options={"toy": True},
            extra={"frames": frames},
        )

    def result(self, setup, outcome, report):
        from types import SimpleNamespace

        return SimpleNamespace(report=report, frames=outcome.extra["frames"], out=None, cleaned=[])


def run_toy(version, out=None, stage=None, **options):
    from democli.pipeline import RunOptions, run_stage

    run = RunOptions(workers=0, cache_dir=None, **{k: v for k, v in options.items() if k in ("select", "ignore")})
    extra = {k: v for k, v in options.items() if k not in ("select", "ignore")}
    return run_stage(stage or ToyStage(), version, out, run=run, **extra)


def test_a_toy_stage_gets_the_output_check(chain):
    from democli.errors import UsageError

    before = listing(chain)
    for out in (chain / "v2", chain / "v2" / "sub", chain / "v1"):
        with pytest.raises(UsageError):
            run_toy(chain / "v2", out)
    assert listing(chain) == before


def test_a_toy_stage_gets_f106_the_selection_and_the_counts(chain, tmp_path):
    result = run_toy(chain / "v2")
    report = result.report
    assert report["stage"] == "toy" and report["schema"] == 1
    (f,) = report["findings"]
    assert (f["code"], f["severity"], f["episode"]) == ("F106", "error", BROKEN)
    assert "the toy stage cannot read this one" in f["message"] and f["message"].endswith("; not counted")
    assert report["counts"] == {"F106": 1}
    assert report["episodes"] == {
        "checked": 5,
        "with_errors": 1,
        "with_warnings": 0,
        "dataset_errors": 0,
        "dataset_warnings": 0,
        "kept": 3,
        "removed": {"odd": 2},
    }
    # every episode read but the broken one, with its true frame count
    manifest = json.loads((chain / "v2" / "dataset.json").read_text())
    assert result.frames == {e["id"]: e["frames"] for e in manifest["episodes"] if e["id"] != BROKEN}
    # the contract's rules: and --select / --ignore, without a line of the toy stage
    contract, off = variants(chain / "v2", tmp_path)
    warned = run_toy(chain / "v2", contract=contract, new_contract=True).report
    assert [(f["code"], f["severity"]) for f in warned["findings"]] == [("F106", "warning")]
    assert warned["episodes"]["with_warnings"] == 1 and warned["episodes"]["with_errors"] == 0
    assert run_toy(chain / "v2", contract=off, new_contract=True).report["findings"] == []
    ignored = run_toy(chain / "v2", ignore=("F106",)).report
    assert ignored["findings"] == [] and ignored["counts"] == {}
    assert run_toy(chain / "v2", select=("Q",)).report["findings"] == []


def test_a_toy_stage_writes_a_version_atomically(chain, tmp_path):
    from democli.verify import verify

    out = tmp_path / "v3"
    result = run_toy(chain / "v2", out)
    assert result.out == out
    manifest = json.loads((out / "dataset.json").read_text())
    assert [e["id"] for e in manifest["episodes"]] == ["episode_000000", "episode_000002", "episode_000004"]
    assert manifest["stage"]["command"] == "toy" and manifest["stage"]["options"] == {"toy": True}
    assert manifest["parent"]["path"] == os.path.relpath(chain / "v2", out)
    assert json.loads((out / "reports" / "toy.json").read_text()) == result.report
    assert json.loads((out / "toy.json").read_text()) == {"note": "toy"}
    assert (out / "splits.json").read_bytes() == (chain / "v2" / "splits.json").read_bytes()  # carried
    removed = json.loads((out / "removed.json").read_text())
    assert removed["stage"] == "toy"
    assert [(r["episode"], r["reason"]) for r in removed["removed"]] == [
        ("episode_000001", "odd"),
        ("episode_000003", "odd"),
    ]
    assert verify(out).ok
    # a write that fails half-way (a sidecar that is not JSON) leaves nothing behind
    broken = tmp_path / "v4"
    with pytest.raises(TypeError):
        run_toy(chain / "v2", broken, stage=ToyStage(sidecar={"not json": {1, 2}}))
    assert not broken.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["v3"]


class FolderStage(ToyStage):
    """The toy stage writing a plain folder of its own (as export does) instead of a version."""

    name = "folder"
    version_needed = False

    def write(self, setup, outcome, report, result):
        from democli.version import AtomicFolder

        output = AtomicFolder(setup.out, force=setup.run.force, kind="folder")
        with output:
            output.write_document("frames.json", outcome.extra["frames"])
            output.write_document("reports/folder.json", report)
            output.commit()
        result.wrote = "frames.json"
        return list(output.cleaned)


def test_a_stage_that_writes_another_kind_of_output_gets_the_runner_but_not_the_version_write(chain, tmp_path):
    out = tmp_path / "folder"
    result = run_toy(chain / "v2", out, stage=FolderStage())
    assert result.out == out and result.cleaned == [] and result.wrote == "frames.json"
    # its own files only: no dataset.json, contract.yaml, removed.json or carried sidecars
    assert sorted(str(p.relative_to(out)) for p in out.rglob("*") if p.is_file()) == [
        "frames.json",
        "reports/folder.json",
    ]
    assert json.loads((out / "frames.json").read_text()) == result.frames
    report = json.loads((out / "reports" / "folder.json").read_text())
    assert report == result.report and report["stage"] == "folder"
    assert report["counts"] == {"F106": 1} and report["episodes"]["removed"] == {"odd": 2}  # the runner's report
    # the runner's output check still runs before the stage's write
    from democli.errors import UsageError

    with pytest.raises(UsageError):
        run_toy(chain / "v2", chain / "v2" / "inside", stage=FolderStage())
    assert not (chain / "v2" / "inside").exists()


# -- merge: F106 of any source's episode, from the runner, at the first source's contract's severity --


@pytest.fixture(scope="module")
def merged_sources(chain, tmp_path_factory):
    """For each of the contract as is, F106 at warning and F106 off: a version of the raw episodes (a)
    and a copy of it (b) whose episode_000004 is a link out of it the manifest does not vouch for."""
    root = tmp_path_factory.mktemp("merge-f106")
    contract, off = variants(chain / "v2", root)
    outside = root / "outside.h5"
    shutil.copy(chain / "raw" / "episode_000001.h5", outside)
    pairs = {}
    for rules, given in (("as-is", []), ("warning", ["--contract", contract]), ("off", ["--contract", off])):
        a, b = root / rules / "a", root / rules / "b"
        r = invoke("validate", chain / "raw", *given, "-o", a, "-j", "0")
        assert r.exit_code == 0, r.output
        shutil.copytree(a, b, symlinks=True)
        episode = b / "episodes" / "episode_000004.h5"
        episode.unlink()
        episode.symlink_to(os.path.relpath(outside, episode.parent))
        pairs[rules] = (b, a)
    return pairs


def merge_f106(pair, *extra):
    r = invoke("merge", *pair, "--names", "b,a", "-j", "0", "--no-cache", "--report-format", "json", *extra)
    assert r.exit_code in (0, 1), r.output
    findings = json.loads(r.stdout)["findings"]
    return [(f["code"], f["severity"], f["episode"], f["message"]) for f in findings if f["code"] == "F106"]


def test_merge_f106_is_the_runners_at_the_contracts_severity_and_can_be_silenced(merged_sources):
    ((code, severity, episode, message),) = merge_f106(merged_sources["as-is"])
    assert (code, severity, episode) == ("F106", "error", "b__episode_000004")  # the merged id
    assert message.startswith("reading the episode failed: ") and "symbolic link" in message
    assert message.endswith("; not compared for duplicates")
    assert [f[:3] for f in merge_f106(merged_sources["warning"])] == [("F106", "warning", "b__episode_000004")]
    assert merge_f106(merged_sources["off"]) == []
    assert merge_f106(merged_sources["as-is"], "--ignore", "F106") == []
    assert [f[:3] for f in merge_f106(merged_sources["as-is"], "--select", "F1")] == [
        ("F106", "error", "b__episode_000004")
    ]
