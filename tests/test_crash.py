"""Crash safety of every stage (issue 7): SIGKILL at exact points, then check what is left.

Each run is a forked child that runs the real command line with DEMOCLI_KILL_AT=POINT:N
(democli.version.crash_point), so it dies at one exact step: after N episode results are merged,
after N files are linked into the temporary folder, after N sidecars, right after the manifest is
written, just before the rename into place, between the two renames of a --force replace, and
right after the rename. After every kill:

- OUT is absent, or complete: byte-identical to an uninterrupted run (or, with --force, to the
  output it was replacing), and `democli verify` finds nothing;
- every file of the input (raw folder and every version) is byte-identical to before;
- a rerun with --force exits 0, writes exactly the uninterrupted run's bytes, and leaves no
  temporary folder, old folder or lock file beside OUT.
"""

from __future__ import annotations

import hashlib
import json
import multiprocessing as mp
import os
import shutil
import signal
from pathlib import Path

import pytest

from democli.version import KILL_ENV
from democli.verify import verify

from conftest import CONTRACT

FORK = mp.get_context("fork")
EPISODES = 6
SPLIT = ["--group-by", "", "--ratios", "train=0.6,val=0.2,test=0.2"]  # six episodes fill three splits


def _child(argv: list[str], kill: str | None) -> None:
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, 1)
    os.dup2(devnull, 2)
    if kill:
        os.environ[KILL_ENV] = kill
    from democli.cli.app import app

    try:
        app(argv, prog_name="democli", standalone_mode=True)
    except SystemExit as e:
        os._exit(e.code if isinstance(e.code, int) else 1)
    os._exit(0)


def cli(argv, kill: str | None = None) -> int:
    child = FORK.Process(target=_child, args=([str(a) for a in argv], kill))
    child.start()
    child.join(120)
    assert child.exitcode is not None, f"{argv} hung"
    return child.exitcode


def snapshot(root: Path) -> dict[str, str]:
    """Every file and link below root, with its content hash (links: their target text)."""
    out = {}
    for d, dirs, files in os.walk(root):
        dirs.sort()
        for name in sorted(files) + [x for x in dirs if os.path.islink(os.path.join(d, x))]:
            p = Path(d) / name
            rel = p.relative_to(root).as_posix()
            if p.is_symlink():
                out[rel] = "link:" + os.readlink(p)
            else:
                out[rel] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def leftovers(out: Path) -> list[str]:
    return sorted(p.name for p in out.parent.iterdir() if p.name.startswith(f".{out.name}."))


@pytest.fixture(scope="module")
def lineage(tmp_path_factory):
    """raw -> v1 (validate) -> v2 (split) -> v3 (normalize), and a batch for append."""
    from democli.synth import synthesize, write_one

    base = tmp_path_factory.mktemp("crash")
    os.environ.setdefault("DEMOCLI_CACHE_DIR", str(base / "cache"))
    synthesize(base / "raw", episodes=EPISODES, seed=5, faults="none", workers=1)
    write_one(base / "raw", 5, 2, "quaternion_scale")  # so clean --repair writes a repaired episode
    shutil.copy(CONTRACT, base / "raw" / "contract.yaml")
    synthesize(base / "batch", episodes=2, seed=9, faults="none", workers=1)
    shutil.copy(CONTRACT, base / "batch" / "contract.yaml")  # one contract, so v1 and vb merge
    assert cli(["validate", base / "raw", "-o", base / "v1", "-j", "0"]) == 0
    assert cli(["split", base / "v1", *SPLIT, "-o", base / "v2", "-j", "0"]) == 0
    assert cli(["normalize", base / "v2", "-o", base / "v3", "-j", "0"]) == 0
    assert cli(["validate", base / "batch", "-o", base / "vb", "-j", "0"]) == 0
    return base


# stage -> (argv without -o, whether OUT is a democli version)
def stages(base: Path) -> dict[str, tuple[list, bool]]:
    return {
        "validate": (["validate", base / "raw"], True),
        "clean": (["clean", base / "v1", "--repair", "quaternions"], True),
        "dedup": (["dedup", base / "v1"], True),
        "filter": (["filter", base / "v1"], True),
        "split": (["split", base / "v1", *SPLIT], True),
        "normalize": (["normalize", base / "v2"], True),
        "append": (["append", base / "v1", base / "batch", "--id-prefix", "b_"], True),
        "annotate": (["annotate", "auto", base / "v1"], True),
        "export-lerobot": (["export", base / "v3", "--to", "lerobot"], False),
        "export-rlds": (["export", base / "v3", "--to", "rlds"], False),
        "annotate-export": (["annotate", "export", base / "v1", "--label-studio", "--no-video"], False),
        "trim": (["trim", base / "v1", "--inside"], True),
        "merge": (["merge", base / "v1", base / "vb"], True),
        "export-fps": (["export", base / "v3", "--to", "lerobot", "--fps", "5"], False),
        "export-image-size": (["export", base / "v3", "--to", "rlds", "--image-size", "32x48"], False),
    }


def results(base: Path, stage: str) -> int:
    """How many episode results the stage's map merges: its kill points after the first, half, last."""
    if stage == "append":
        return 2  # only the batch is checked
    if stage == "merge":  # both sources' episodes
        return EPISODES + 2
    if stage == "normalize":  # statistics come from train only
        splits = json.loads((base / "v2" / "splits.json").read_text())["episodes"]
        return sum(1 for s in splits.values() if s == "train")
    return EPISODES


def fresh_points(base: Path, stage: str) -> list[str]:
    """Kill points of a run writing a new OUT."""
    n = results(base, stage)
    merged = [f"result:{k}" for k in sorted({1, (n + 1) // 2, n})]
    if not stages(base)[stage][1]:  # not a version: its writer writes files, then renames
        return [*merged, "sidecar:1", "sidecar:3", "rename:1", "committed:1"]
    return [
        *merged,
        "link:1",
        f"link:{EPISODES - 1}",
        "sidecar:1",
        "sidecar:2",
        "manifest:1",
        "rename:1",
        "committed:1",
    ]


# Kill points of a --force run replacing an existing OUT.
REPLACE = ["replace:1", "rename:1", "committed:1"]


def check_kill(
    base: Path,
    argv: list,
    is_version: bool,
    point: str,
    reference: dict,
    *,
    replacing: dict | None = None,
    workers: str = "0",
) -> None:
    out = base / "out"
    before = {name: snapshot(base / name) for name in ("raw", "batch", "v1", "v2", "v3", "vb")}
    force = ["--force"] if replacing is not None else []
    code = cli([*argv, "-o", out, "-j", workers, *force], kill=point)
    assert code == -signal.SIGKILL, f"{point} was never reached (exit {code})"
    if os.path.lexists(out):
        now = snapshot(out)
        assert now == reference or (replacing is not None and now == replacing), (
            f"after a kill at {point}, OUT is neither absent nor a complete output"
        )
        if is_version:
            assert verify(out).ok
    assert {name: snapshot(base / name) for name in before} == before, f"kill at {point} changed the input"
    assert cli([*argv, "-o", out, "-j", "0", "--force"]) == 0
    assert snapshot(out) == reference, f"the rerun after a kill at {point} differs from an uninterrupted run"
    assert leftovers(out) == [], f"left beside OUT after the rerun: {leftovers(out)}"


def run_matrix(base: Path, stage: str, fresh: list[str], replace: list[str]) -> int:
    """Kill the stage at every point; returns the number of kill points tried (all must pass)."""
    argv, is_version = stages(base)[stage]
    out = base / "out"
    shutil.rmtree(out, ignore_errors=True)
    assert cli([*argv, "-o", out, "-j", "0"]) == 0
    reference = snapshot(out)
    if is_version:
        assert verify(out).ok
    if stage == "clean":  # the kills must hit a run that writes a repaired episode from its scratch folder
        assert json.loads((out / "reports" / "clean.json").read_text())["repaired"]
    tried = 0
    for point in fresh:
        shutil.rmtree(out, ignore_errors=True)
        check_kill(base, argv, is_version, point, reference)
        tried += 1
    for point in replace:
        # The output being replaced is a different complete output: v1, or another format's export.
        shutil.rmtree(out, ignore_errors=True)
        if is_version:
            shutil.copytree(base / "v1", out, symlinks=True)
        elif stage == "annotate-export":  # another project of the same version
            assert cli([*argv, "--url-prefix", "/other/", "-o", out, "-j", "0"]) == 0
        else:
            other = "rlds" if "lerobot" in argv else "lerobot"
            assert cli(["export", base / "v3", "--to", other, "-o", out, "-j", "0"]) == 0
        old = snapshot(out)
        check_kill(base, argv, is_version, point, reference, replacing=old)
        tried += 1
    shutil.rmtree(out, ignore_errors=True)
    print(f"{stage}: {tried} kill points, none left a bad state")
    return tried


def test_kill_points_of_validate(lineage):
    """The fast subset: validate, which every lineage starts with, at every point."""
    fresh = fresh_points(lineage, "validate")
    assert run_matrix(lineage, "validate", fresh, REPLACE) == len(fresh) + len(REPLACE) == 13


def test_a_kill_with_worker_processes_leaves_no_partial_output(lineage):
    argv, _ = stages(lineage)["filter"]
    out = lineage / "out"
    shutil.rmtree(out, ignore_errors=True)
    assert cli([*argv, "-o", out, "-j", "0"]) == 0
    reference = snapshot(out)
    shutil.rmtree(out)
    check_kill(lineage, argv, True, "result:2", reference, workers="2")
    shutil.rmtree(out)


@pytest.mark.slow
@pytest.mark.parametrize(
    "stage",
    [
        "clean",
        "dedup",
        "filter",
        "split",
        "normalize",
        "append",
        "annotate",
        "trim",
        "merge",
        "export-lerobot",
        "export-rlds",
        "annotate-export",
        "export-fps",
        "export-image-size",
    ],
)
def test_kill_points_of_every_stage(lineage, stage):
    fresh = fresh_points(lineage, stage)
    assert run_matrix(lineage, stage, fresh, REPLACE) == len(fresh) + len(REPLACE)


@pytest.mark.parametrize("stage", ["clean", "trim", "merge"])
def test_a_kill_while_episodes_are_rewritten_leaves_no_scratch_folder(lineage, stage):
    """clean --repair, trim and merge write episodes into ``.OUT.KIND-PID`` beside OUT
    (version.scratch_folder); killed, they leave it, and the next writer of OUT removes it. trim's
    and merge's were once left for ever: clean_leftovers knew only clean's."""
    argv, _ = stages(lineage)[stage]
    out = lineage / "out"
    shutil.rmtree(out, ignore_errors=True)
    assert cli([*argv, "-o", out, "-j", "0"]) == 0
    reference = snapshot(out)
    shutil.rmtree(out)
    assert cli([*argv, "-o", out, "-j", "0"], kill="result:1") == -signal.SIGKILL
    left = leftovers(out)
    assert len(left) == 1 and left[0].startswith(f".out.{stage}-"), left
    assert cli([*argv, "-o", out, "-j", "0"]) == 0
    assert snapshot(out) == reference and leftovers(out) == []
    shutil.rmtree(out)


@pytest.mark.parametrize("stage", ["trim", "merge", "export-fps", "export-image-size"])
def test_a_kill_in_the_surgery_stages_leaves_no_partial_output(lineage, stage):
    """The quick subset for trim, merge, export --fps and --image-size (every point runs in the slow
    matrix above): a kill mid-map, and one just before the rename into place."""
    fresh = [f"result:{results(lineage, stage) // 2}", "rename:1"]
    assert run_matrix(lineage, stage, fresh, []) == 2


def test_kill_points_of_synth(tmp_path):
    """synth writes through the same atomic folder: a kill leaves no OUT or a complete one."""
    out = tmp_path / "synth"
    argv = ["synth", out, "--episodes", "3", "--seed", "4"]
    assert cli(argv) == 0
    reference = snapshot(out)
    for point in ("sidecar:1", "sidecar:3", "rename:1", "committed:1"):
        shutil.rmtree(out)
        assert cli(argv, kill=point) == -signal.SIGKILL, f"{point} was never reached"
        assert not os.path.lexists(out) or snapshot(out) == reference, point
        shutil.rmtree(out, ignore_errors=True)
        assert cli(argv) == 0
        assert snapshot(out) == reference, f"the rerun after a kill at {point} differs"
        assert leftovers(out) == [], f"left beside OUT after the rerun: {leftovers(out)}"


def test_kill_points_of_a_report_file(lineage, tmp_path):
    """A rendered page (report -o) is written whole beside itself and renamed: a kill leaves the
    old page or none, never half of one."""
    out = tmp_path / "report.html"
    argv = ["report", lineage / "v3", "-o", out, "-j", "0", "--force"]
    assert cli(argv) == 0
    reference = out.read_bytes()
    for point in ("rename:1", "committed:1"):
        out.write_bytes(b"the previous page")
        assert cli(argv, kill=point) == -signal.SIGKILL, f"{point} was never reached"
        assert out.read_bytes() in (b"the previous page", reference), point
        assert cli(argv) == 0 and out.read_bytes() == reference
        assert leftovers(out) == [], f"left beside OUT after the rerun: {leftovers(out)}"


# -- Ctrl-C: exit 130, one line, nothing written (docs/security.md) ---------------------------

HANG_GUARD_S = 300  # only so a regression fails instead of hanging the suite


def interrupt_at(argv: list, point: str, cwd: Path) -> tuple[int, str, str]:
    """Run democli in its own process group, frozen by DEMOCLI_STOP_AT at ``point`` (the test waits
    for that stop, an event, not a timer); then Ctrl-C the whole group as a terminal does, and
    let it go on."""
    import subprocess
    import sys

    import democli as pkg

    src = str(Path(pkg.__file__).resolve().parents[1])
    env = {**os.environ, "PYTHONPATH": src + os.pathsep + os.environ.get("PYTHONPATH", ""), "DEMOCLI_STOP_AT": point}
    env.pop(KILL_ENV, None)
    p = subprocess.Popen(
        [sys.executable, "-m", "democli", *map(str, argv)],
        cwd=cwd,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    try:
        _, status = os.waitpid(p.pid, os.WUNTRACED)
        assert os.WIFSTOPPED(status), f"{argv} ended before reaching {point}: {p.communicate()}"
        os.killpg(p.pid, signal.SIGINT)
        os.killpg(p.pid, signal.SIGCONT)
        out, err = p.communicate(timeout=HANG_GUARD_S)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()
    return p.returncode, out, err


@pytest.mark.parametrize(
    "stage",
    [
        "validate",
        "clean",
        "dedup",
        "filter",
        "split",
        "normalize",
        "append",
        "annotate",
        "trim",
        "merge",
        "export-lerobot",
        "export-rlds",
    ],
)
def test_ctrl_c_is_exit_130_one_line_and_nothing_written(lineage, tmp_path, stage):
    argv, _ = stages(lineage)[stage]
    before = snapshot(lineage)
    out = tmp_path / "out"
    code, stdout, stderr = interrupt_at([*argv, "-o", out, "-j", "2"], "result:1", tmp_path)
    assert (code, stderr) == (130, "Interrupted; nothing was written.\n"), stdout
    assert not out.exists() and leftovers(out) == []
    assert sorted(os.listdir(tmp_path)) == []
    assert snapshot(lineage) == before


def test_ctrl_c_during_the_manifest_write_writes_nothing(lineage, tmp_path):
    out = tmp_path / "out"
    code, _, stderr = interrupt_at(["validate", lineage / "raw", "-o", out, "-j", "0"], "manifest:1", tmp_path)
    assert (code, stderr) == (130, "Interrupted; nothing was written.\n")
    assert sorted(os.listdir(tmp_path)) == []
