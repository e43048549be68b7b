"""The version folder: manifest, hashes, links, locks and atomic rename, on real files."""

from __future__ import annotations

import errno
import hashlib
import json
import multiprocessing as mp
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
import xxhash

from democli import version
from democli.errors import InputError, LockedError, OutputExistsError, WriteError
from democli.version import (
    FORMAT_VERSION,
    MANIFEST,
    VersionWriter,
    bring_in,
    build_manifest,
    canonical_json,
    file_hash,
    is_version,
    read_manifest,
    safe_relpath,
    sha256_file,
    tmp_write,
)

FORK = mp.get_context("fork")
CONTRACT = {"name": "tabletop-pick-place", "version": "1.0.0", "sha256": "ab" * 32}
STAGE = {"command": "validate", "options": {"fail_on": "error"}, "democli": "0.1.0"}


def manifest(episodes=(), parent=None):
    return build_manifest(
        name="demo", contract=CONTRACT, parent=parent, stage=STAGE, sidecars={}, episodes=list(episodes)
    )


def dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()  # reaped: nothing has this pid until the kernel wraps around
    return p.pid


def leftovers(parent: Path, name: str) -> list[str]:
    return sorted(p.name for p in parent.iterdir() if p.name.startswith(f".{name}."))


def write_simple(out: Path, payload: dict | None = None, **kw) -> VersionWriter:
    with VersionWriter(out, **kw) as w:
        w.write_json("reports/validate.json", payload or {"findings": []})
        w.commit(manifest())
    return w


# -- canonical JSON, paths, hashes --------------------------------------------------------


def test_canonical_json_is_deterministic():
    a = {"b": 1, "a": {"z": [1.0, 0.1, 1e-300], "y": "é日本"}}
    b = {"a": {"y": "é日本", "z": [1.0, 0.1, 1e-300]}, "b": 1}
    assert canonical_json(a) == canonical_json(b)
    assert canonical_json(a) == (
        '{\n  "a": {\n    "y": "é日本",\n    "z": [\n      1.0,\n      0.1,\n      1e-300\n    ]\n  },\n  "b": 1\n}\n'
    ).encode("utf-8")
    with pytest.raises(ValueError):
        canonical_json({"x": float("nan")})


@pytest.mark.parametrize("bad", ["../x", "/abs", "a/../b", "a\x00b", "a\\b", "", "a//b", "a/", "./a", ".."])
def test_safe_relpath_rejects(bad):
    with pytest.raises(InputError):
        safe_relpath(bad)


def test_safe_relpath_accepts_plain_relative_paths():
    assert safe_relpath("episodes/session_1__ep_000042.h5") == "episodes/session_1__ep_000042.h5"
    assert safe_relpath("reports/validate.json") == "reports/validate.json"


def test_hashes_stream_over_several_blocks(tmp_path):
    data = os.urandom(3 * (1 << 20) + 17)
    f = tmp_path / "ep.h5"
    f.write_bytes(data)
    assert sha256_file(f) == hashlib.sha256(data).hexdigest()
    assert file_hash(f) == "xxh3_128:" + xxhash.xxh3_128_hexdigest(data)


def test_tmp_write_replaces_atomically_and_leaves_no_temp(tmp_path):
    target = tmp_path / "cache" / "ab" / "entry.json"
    tmp_write(target, b"one")
    tmp_write(target, b"two")
    assert target.read_bytes() == b"two"
    assert os.listdir(target.parent) == ["entry.json"]


# -- bring_in -------------------------------------------------------------------------------


def test_bring_in_links_on_one_filesystem_without_copying(tmp_path):
    src = tmp_path / "v1" / "episodes" / "ep.h5"
    src.parent.mkdir(parents=True)
    src.write_bytes(b"x" * 10_000)
    dst = tmp_path / "v2" / "episodes" / "ep.h5"
    method = bring_in(src, dst)
    assert method in ("reflink", "hardlink")
    if method == "hardlink":
        assert os.stat(dst).st_ino == os.stat(src).st_ino
    else:  # a clone: its own inode, shared extents
        assert os.stat(dst).st_ino != os.stat(src).st_ino
    assert dst.read_bytes() == src.read_bytes()


def test_bring_in_falls_back_to_a_relative_reference(tmp_path, monkeypatch):
    def no_reflink(src, dst):
        raise OSError(errno.EOPNOTSUPP, os.strerror(errno.EOPNOTSUPP))

    def cross_device(src, dst, **kw):
        raise OSError(errno.EXDEV, os.strerror(errno.EXDEV))

    monkeypatch.setattr(version.links, "_reflink", no_reflink)
    monkeypatch.setattr(version.links.os, "link", cross_device)
    src = tmp_path / "v1" / "episodes" / "ep.h5"
    src.parent.mkdir(parents=True)
    src.write_bytes(b"payload")
    dst = tmp_path / "v2" / "episodes" / "ep.h5"
    assert bring_in(src, dst) == "reference"
    assert dst.is_symlink() and not os.path.isabs(os.readlink(dst))
    assert dst.resolve() == src.resolve()
    # A reference to a reference points straight at the real file: chains stay one hop.
    dst3 = tmp_path / "v3" / "episodes" / "ep.h5"
    assert bring_in(dst, dst3) == "reference"
    assert os.readlink(dst3) == os.path.join("..", "..", "v1", "episodes", "ep.h5")


def test_bring_in_never_falls_back_on_a_real_failure(tmp_path, monkeypatch):
    def full(src, dst, **kw):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(version.links, "_reflink", full)
    src = tmp_path / "a.h5"
    src.write_bytes(b"a")
    with pytest.raises(OSError) as e:
        bring_in(src, tmp_path / "out" / "a.h5")
    assert e.value.errno == errno.ENOSPC
    assert not os.path.lexists(tmp_path / "out" / "a.h5")
    with pytest.raises(FileNotFoundError):  # no dangling reference to a missing file
        bring_in(tmp_path / "missing.h5", tmp_path / "out" / "b.h5")
    assert not os.path.lexists(tmp_path / "out" / "b.h5")


# -- manifest -------------------------------------------------------------------------------


def test_build_manifest_sorts_episodes_and_refuses_duplicate_ids():
    eps = [
        {"id": "b", "source": {"path": "episodes/b.h5", "locator": None}, "hash": "h2", "frames": 5, "bytes": 10},
        {
            "id": "a",
            "source": {"path": "sources/robomimic.hdf5", "locator": "demo_7"},
            "hash": "h1",
            "frames": 3,
            "bytes": 6,
        },
    ]
    assert [e["id"] for e in manifest(eps)["episodes"]] == ["a", "b"]
    with pytest.raises(InputError, match="'b'"):
        manifest(eps + [dict(eps[0])])
    with pytest.raises(InputError):
        manifest([{**eps[0], "source": {"path": "../v1/episodes/b.h5", "locator": None}}])
    assert manifest(parent={"path": "../v3-dedup", "sha256": "c" * 64})["parent"] == {
        "path": "../v3-dedup",
        "sha256": "c" * 64,
    }
    with pytest.raises(InputError):
        manifest(parent={"path": "/data/v3", "sha256": "c" * 64})


def test_read_manifest_refuses_what_it_cannot_trust(tmp_path):
    v = tmp_path / "v1"
    v.mkdir()
    with pytest.raises(InputError, match=str(v / MANIFEST)):
        read_manifest(v)
    assert not is_version(v)
    (v / MANIFEST).write_text("{not json")
    with pytest.raises(InputError, match="not valid JSON"):
        read_manifest(v)
    (v / MANIFEST).write_bytes(canonical_json({**manifest(), "format": FORMAT_VERSION + 1}))
    with pytest.raises(InputError, match="format 2 is not supported"):
        read_manifest(v)
    evil = {"id": "x", "source": {"path": "../../etc/passwd", "locator": None}, "hash": "h", "frames": 1, "bytes": 1}
    (v / MANIFEST).write_bytes(canonical_json({**manifest(), "episodes": [evil]}))
    with pytest.raises(InputError, match="unsafe path"):
        read_manifest(v)
    assert is_version(v)


# -- VersionWriter --------------------------------------------------------------------------


def test_commit_writes_the_exact_manifest_with_sidecar_hashes(tmp_path):
    raw = tmp_path / "raw"
    raw.mkdir()
    for name in ("ep_b", "ep_a"):
        (raw / f"{name}.h5").write_bytes(name.encode() * 100)
    contract_bytes = b"contract: tabletop-pick-place\nversion: 1.0.0\n"

    def write(out: Path) -> VersionWriter:
        with VersionWriter(out) as w:
            w.write_bytes("contract.yaml", contract_bytes)
            w.write_json("reports/validate.json", {"findings": [], "stage": "validate"})
            w.write_text("annotations/ep_a.json", '{"success": true}\n')
            w.path("quality.json").write_bytes(b"{}\n")  # as an external writer would
            w.record_sidecar("quality.json")
            w.path("stats.json").write_bytes(b"[]\n")  # never recorded: found at commit
            eps = []
            for name in ("ep_b", "ep_a"):
                rel = f"episodes/{name}.h5"
                assert w.add_episode_file(raw / f"{name}.h5", rel) in ("reflink", "hardlink")
                eps.append(
                    {
                        "id": name,
                        "source": {"path": rel, "locator": None},
                        "hash": file_hash(raw / f"{name}.h5"),
                        "frames": 10,
                        "bytes": 400,
                    }
                )
            w.commit(manifest(eps))
        return w

    out = tmp_path / "v1"
    write(out)
    sha = lambda b: hashlib.sha256(b).hexdigest()  # noqa: E731
    expected = {
        "format": 1,
        "name": "demo",
        "contract": CONTRACT,
        "parent": None,
        "stage": STAGE,
        "sidecars": {
            "annotations/ep_a.json": sha(b'{"success": true}\n'),
            "contract.yaml": sha(contract_bytes),
            "quality.json": sha(b"{}\n"),
            "reports/validate.json": sha(canonical_json({"findings": [], "stage": "validate"})),
            "stats.json": sha(b"[]\n"),
        },
        "episodes": [
            {
                "id": n,
                "source": {"path": f"episodes/{n}.h5", "locator": None},
                "hash": "xxh3_128:" + xxhash.xxh3_128_hexdigest(n.encode() * 100),
                "frames": 10,
                "bytes": 400,
            }
            for n in ("ep_a", "ep_b")
        ],
    }
    expected["digest"] = "sha256:" + sha(canonical_json(expected))
    assert json.loads((out / MANIFEST).read_bytes()) == expected
    assert (out / MANIFEST).read_bytes() == canonical_json(expected)
    assert read_manifest(out) == expected and is_version(out)
    assert leftovers(tmp_path, "v1") == []  # no lock, no temp folder
    write(tmp_path / "again")
    assert (tmp_path / "again" / MANIFEST).read_bytes() == (out / MANIFEST).read_bytes()


def test_an_existing_out_is_refused_without_force_and_replaced_with_it(tmp_path):
    out = tmp_path / "v2"
    write_simple(out, {"run": 1})
    with pytest.raises(OutputExistsError) as e:
        write_simple(out, {"run": 2})
    assert e.value.message == f"{out} already exists"
    assert e.value.hint == "pass --force to replace it, or choose another -o"
    assert json.loads((out / "reports/validate.json").read_text()) == {"run": 1}
    write_simple(out, {"run": 2}, force=True)
    assert json.loads((out / "reports/validate.json").read_text()) == {"run": 2}
    assert leftovers(tmp_path, "v2") == []


def test_force_does_not_replace_a_folder_democli_did_not_write(tmp_path):
    out = tmp_path / "home"
    out.mkdir()
    (out / "thesis.tex").write_text("precious")
    with pytest.raises(OutputExistsError, match="is not a democli version"):
        write_simple(out, force=True)
    assert (out / "thesis.tex").read_text() == "precious"


def test_a_failed_replace_keeps_the_old_version(tmp_path, monkeypatch):
    out = tmp_path / "v2"
    write_simple(out, {"run": 1})
    real_rename = os.rename

    def refuse_new(a, b):
        if Path(a).name.startswith(".v2.tmp-"):
            raise OSError(errno.EACCES, os.strerror(errno.EACCES), str(a))
        real_rename(a, b)

    monkeypatch.setattr(version.writer.os, "rename", refuse_new)
    with pytest.raises(WriteError, match=rf"cannot write {out}: Permission denied"):
        write_simple(out, {"run": 2}, force=True)
    monkeypatch.undo()
    assert json.loads((out / "reports/validate.json").read_text()) == {"run": 1}
    assert leftovers(tmp_path, "v2") == []


@pytest.mark.parametrize("exc", [ValueError("boom"), KeyboardInterrupt()])
def test_an_exception_inside_the_block_leaves_nothing(tmp_path, exc):
    out = tmp_path / "v3"
    with pytest.raises(type(exc)):
        with VersionWriter(out) as w:
            w.write_json("reports/x.json", {})
            raise exc
    assert not out.exists() and not w.root.exists()
    assert leftovers(tmp_path, "v3") == []


def test_leaving_the_block_without_commit_is_a_bug_not_a_silent_success(tmp_path):
    with pytest.raises(RuntimeError, match="without commit"):
        with VersionWriter(tmp_path / "v") as w:
            w.write_json("a.json", {})
    assert leftovers(tmp_path, "v") == [] and not (tmp_path / "v").exists()


def test_episode_files_go_under_episodes_or_sources(tmp_path):
    (tmp_path / "a.h5").write_bytes(b"a")
    with pytest.raises(ValueError):
        with VersionWriter(tmp_path / "v") as w:
            w.add_episode_file(tmp_path / "a.h5", "a.h5")


# -- locks ----------------------------------------------------------------------------------


def test_a_live_lock_refuses_a_second_writer(tmp_path):
    out = tmp_path / "v4"
    sleeper = subprocess.Popen(["sleep", "30"])
    try:
        host = socket.gethostname()
        lock = tmp_path / ".v4.lock"
        lock.write_text(json.dumps({"pid": sleeper.pid, "host": host}))
        with pytest.raises(LockedError) as e:
            write_simple(out)
        assert e.value.message == (f"{out} is being written by another democli run (pid {sleeper.pid} on {host})")
        assert e.value.hint == ("wait for it to finish, or remove the lock file if that process is gone")
        assert json.loads(lock.read_text())["pid"] == sleeper.pid  # not taken over
        assert not out.exists() and leftovers(tmp_path, "v4") == [".v4.lock"]
    finally:
        sleeper.kill()
        sleeper.wait()


def test_a_lock_from_another_host_is_never_presumed_dead(tmp_path):
    (tmp_path / ".v4.lock").write_text(json.dumps({"pid": dead_pid(), "host": "gpu-node-7"}))
    with pytest.raises(LockedError, match="on gpu-node-7"):
        write_simple(tmp_path / "v4")


def test_a_stale_lock_is_taken_over_and_its_temp_folder_cleaned(tmp_path):
    out = tmp_path / "v4"
    pid = dead_pid()
    (tmp_path / ".v4.lock").write_text(json.dumps({"pid": pid, "host": socket.gethostname()}))
    stale = tmp_path / f".v4.tmp-{pid}"
    (stale / "reports").mkdir(parents=True)
    (stale / "reports" / "half.json").write_text("{")
    with VersionWriter(out) as w:
        held = json.loads((tmp_path / ".v4.lock").read_text())
        assert held == {"pid": os.getpid(), "host": socket.gethostname()}
        w.commit(manifest())
    assert w.cleaned == [stale] and not stale.exists()
    assert is_version(out) and leftovers(tmp_path, "v4") == []


def test_a_zombie_holder_is_dead(tmp_path):
    z = subprocess.Popen([sys.executable, "-c", "pass"])
    deadline = time.monotonic() + 10
    while version.lock.pid_alive(z.pid) and time.monotonic() < deadline:
        time.sleep(0.01)  # exited but not reaped: a zombie until z.wait()
    try:
        os.kill(z.pid, 0)  # still answers signals
        (tmp_path / ".v.lock").write_text(json.dumps({"pid": z.pid, "host": socket.gethostname()}))
        assert is_version(write_simple(tmp_path / "v").out)
    finally:
        z.wait()


def test_the_flock_refuses_a_second_writer_in_the_same_process(tmp_path):
    with VersionWriter(tmp_path / "v") as w:
        with pytest.raises(LockedError, match=rf"\(pid {os.getpid()} on "):
            VersionWriter(tmp_path / "v").__enter__()
        w.commit(manifest())
    assert is_version(tmp_path / "v")


def test_an_interrupted_force_replace_is_rolled_back(tmp_path):
    out = tmp_path / "v5"
    write_simple(out, {"run": 1})
    old = tmp_path / f".v5.old-{dead_pid()}"
    os.rename(out, old)  # as if killed between the two renames of --force
    w = VersionWriter(out)
    with pytest.raises(OutputExistsError):
        w.__enter__()
    assert w.cleaned == [old]
    assert json.loads((out / "reports/validate.json").read_text()) == {"run": 1}


def _race(out, n, barrier, losers, results):
    try:
        barrier.wait(10)
        with VersionWriter(out) as w:
            deadline = time.monotonic() + 10
            while losers.value < n - 1 and time.monotonic() < deadline:
                time.sleep(0.005)  # hold the lock until every other writer has tried
            w.write_json("reports/race.json", {"pid": os.getpid()})
            w.commit(manifest())
        results.put(("ok", os.getpid()))
    except LockedError as e:
        with losers.get_lock():
            losers.value += 1
        results.put(("locked", e.message))
    except BaseException as e:  # reported, so the test shows it instead of hanging
        with losers.get_lock():
            losers.value += 1
        results.put(("error", repr(e)))


@pytest.mark.parametrize("n", [2, 4])
def test_concurrent_writers_exactly_one_wins(tmp_path, n):
    for round_ in range(3):
        out = tmp_path / f"v{round_}"
        barrier, losers, results = FORK.Barrier(n), FORK.Value("i", 0), FORK.Queue()
        procs = [FORK.Process(target=_race, args=(out, n, barrier, losers, results)) for _ in range(n)]
        for p in procs:
            p.start()
        got = [results.get(timeout=30) for _ in procs]
        for p in procs:
            p.join(10)
        kinds = sorted(k for k, _ in got)
        assert kinds == ["locked"] * (n - 1) + ["ok"], got
        winner = next(v for k, v in got if k == "ok")
        assert all(f"(pid {winner} on " in v for k, v in got if k == "locked"), got
        assert read_manifest(out)["format"] == FORMAT_VERSION
        assert json.loads((out / "reports/race.json").read_text()) == {"pid": winner}
        assert leftovers(tmp_path, out.name) == []


def _write_then_hang(out, src, ready):
    with VersionWriter(out) as w:
        w.write_json("reports/validate.json", {"findings": []})
        w.add_episode_file(src, "episodes/ep.h5")
        ready.set()
        time.sleep(60)
        w.commit(manifest())


def test_sigkill_inside_the_block_leaves_no_out_and_the_next_run_cleans_up(tmp_path):
    out, src = tmp_path / "v6", tmp_path / "ep.h5"
    src.write_bytes(b"episode")
    ready = FORK.Event()
    child = FORK.Process(target=_write_then_hang, args=(out, src, ready))
    child.start()
    assert ready.wait(10)
    os.kill(child.pid, signal.SIGKILL)
    child.join(10)
    assert child.exitcode == -signal.SIGKILL
    assert not out.exists()
    assert leftovers(tmp_path, "v6") == [".v6.lock", f".v6.tmp-{child.pid}"]
    w = write_simple(out)
    assert w.cleaned == [tmp_path / f".v6.tmp-{child.pid}"]
    assert is_version(out) and leftovers(tmp_path, "v6") == []


def _fork_worker_then_hang(out, worker_pid, ready):
    with VersionWriter(out) as w:
        pid = os.fork()
        if pid == 0:  # a pool worker outliving its killed parent
            time.sleep(30)
            os._exit(0)
        worker_pid.value = pid
        ready.set()
        time.sleep(60)
        w.commit(manifest())


def test_a_forked_worker_does_not_keep_a_killed_writers_lock(tmp_path):
    out = tmp_path / "v7"
    ready, worker = FORK.Event(), FORK.Value("i", 0)
    child = FORK.Process(target=_fork_worker_then_hang, args=(out, worker, ready))
    child.start()
    assert ready.wait(10)
    try:
        os.kill(child.pid, signal.SIGKILL)
        child.join()  # no timeout: the worker holds the sentinel pipe, so reap directly
        assert version.lock.pid_alive(worker.value)
        write_simple(out)
        assert is_version(out)
    finally:
        os.kill(worker.value, signal.SIGKILL)


# -- write failures -------------------------------------------------------------------------


def test_an_injected_disk_full_names_the_path_and_leaves_nothing(tmp_path, monkeypatch):
    def full(path, data):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(version.writer, "write_file", full)
    out = tmp_path / "v8"
    with pytest.raises(WriteError) as e:
        write_simple(out)
    assert e.value.message == f"cannot write {out / 'reports/validate.json'}: No space left on device"
    assert "free some space" in e.value.hint
    assert not out.exists() and leftovers(tmp_path, "v8") == []


def test_a_disk_full_from_an_external_writer_is_reported_too(tmp_path):
    out = tmp_path / "v9"
    with pytest.raises(WriteError, match=rf"cannot write {out}/episodes/x.h5: No space"):
        with VersionWriter(out) as w:
            p = w.path("episodes/x.h5")
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(p))  # as h5py would
    assert not out.exists() and leftovers(tmp_path, "v9") == []


@pytest.fixture
def tiny_tmpfs(tmp_path):
    mnt = tmp_path / "mnt"
    mnt.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(mnt)], capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here ({r.stderr.strip() or 'not root'})")
    try:
        yield mnt
    finally:  # unmounted whatever the test did
        subprocess.run(["umount", "-l", str(mnt)], check=True)


def test_a_real_disk_full(tiny_tmpfs):
    out = tiny_tmpfs / "v1"
    with pytest.raises(WriteError) as e:
        with VersionWriter(out) as w:
            w.write_bytes("stats.json", b"0" * (2 << 20))
            w.commit(manifest())
    assert e.value.message == f"cannot write {out / 'stats.json'}: No space left on device"
    assert os.listdir(tiny_tmpfs) == []


def test_a_real_disk_full_from_h5py(tiny_tmpfs):
    h5py = pytest.importorskip("h5py")
    out = tiny_tmpfs / "v1"
    with pytest.raises(WriteError) as e:
        with VersionWriter(out) as w:
            with h5py.File(w.path("episodes/ep.h5"), "w") as f:
                f.create_dataset("actions", data=[0.5] * (1 << 18))
            w.commit(manifest())
    assert e.value.message == f"cannot write {out}: No space left on device"
    assert os.listdir(tiny_tmpfs) == []


def test_a_read_only_filesystem(tiny_tmpfs):
    subprocess.run(["mount", "-o", "remount,ro", str(tiny_tmpfs)], check=True)
    with pytest.raises(WriteError, match="Read-only file system") as e:
        write_simple(tiny_tmpfs / "v1")
    assert str(tiny_tmpfs / ".v1.lock") in e.value.message
