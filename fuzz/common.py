"""What every harness shares: a work folder built from the generated templates, the check that
runs one input through democli's reader and per-episode rules, and the atheris entry point.

A harness input passes when democli returns normally or raises a DemocliError (a clear message,
exit 2). MemoryError is accepted too: in a real run the worker's address-space limit turns it
into F106, which is the documented outcome for a file that declares more than it can hold.
Anything else is a crash libFuzzer keeps as ``crash-<sha1>``.
"""

from __future__ import annotations

import atexit
import os
import resource
import shutil
import sys
import tempfile
from pathlib import Path

MEMORY_LIMIT = 3 << 30  # bytes of address space; an allocation past it is a MemoryError


def templates() -> Path:
    """The generated corpus root (DEMOCLI_FUZZ_CORPUS), made once into a temporary folder if unset."""
    given = os.environ.get("DEMOCLI_FUZZ_CORPUS")
    if given:
        return Path(given)
    sys.path.insert(0, str(Path(__file__).parent))
    from corpus import make_corpus

    out = scratch("corpus")
    os.environ["DEMOCLI_FUZZ_CORPUS"] = str(make_corpus(out))
    return out


def scratch(prefix: str) -> Path:
    """A temporary folder removed at exit (libFuzzer's own exit skips this: point TMPDIR at a
    folder you remove, as the CI test does)."""
    path = Path(tempfile.mkdtemp(prefix=f"democli-fuzz-{prefix}-"))
    atexit.register(shutil.rmtree, path, ignore_errors=True)
    return path


def workdir(name: str) -> Path:
    """A private copy of one template folder (the harness overwrites one file of it per input)."""
    dst = scratch(name) / name
    shutil.copytree(templates() / "templates" / name, dst, symlinks=True)
    return dst


def contract():
    from democli.contract import load_contract

    return load_contract(templates() / "templates" / "contract.yaml")


def check_folder(folder: Path, the_contract) -> None:
    """Open ``folder`` as validate does and run every episode's rules in this process."""
    from democli.errors import DemocliError
    from democli.formats import open_input, units
    from democli.stages.validate import CheckContext, check_unit

    try:
        inp = open_input(Path(folder))
    except DemocliError:
        return
    ctx = CheckContext(str(inp.root), the_contract, False, None)
    for unit in units(inp.refs):
        check_unit(ctx, unit)


PLANT_MARK = b"\xffPLANT"  # an input starting with this is a planting program, not file bytes
PLANTS = ("link out", "dangling link", "fifo", "folder", "link to a device", "link inside")


def plant_program(folder: Path, pristine: dict, data: bytes) -> None:
    """Restore ``pristine`` (relative path -> bytes) and apply the planting program after
    PLANT_MARK: byte pairs (entry, kind), each replacing one file or folder of ``folder`` (sorted
    listing, index modulo its length) by a link out of it to junk, a dangling link, a FIFO, a
    folder, a link to /dev/zero or a link to another entry inside. docs/security.md section 7."""
    if folder.exists():
        shutil.rmtree(folder)
    for rel, content in pristine.items():
        (folder / rel).parent.mkdir(parents=True, exist_ok=True)
        (folder / rel).write_bytes(content)
    program = data[len(PLANT_MARK) :][:6]
    junk = folder.parent / "outside-junk"
    junk.write_bytes(b"outside the folder " * 16)
    for entry, kind in zip(program[::2], program[1::2]):
        entries = sorted(p for p in folder.rglob("*"))
        if not entries:
            return
        path = entries[entry % len(entries)]
        other = entries[(entry + 1) % len(entries)]
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path)
        else:
            path.unlink()
        how = PLANTS[kind % len(PLANTS)]
        if how == "link out":
            path.symlink_to(junk)
        elif how == "dangling link":
            path.symlink_to(folder.parent / "nothing-here")
        elif how == "fifo":
            os.mkfifo(path)
        elif how == "folder":
            path.mkdir()
        elif how == "link to a device":
            path.symlink_to("/dev/zero")
        elif other != path:
            path.symlink_to(os.path.relpath(other, path.parent))


def pristine_of(folder: Path) -> dict:
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def accepted(exc: BaseException) -> bool:
    from democli.errors import DemocliError

    return isinstance(exc, (DemocliError, MemoryError))


def guarded(one_input):
    """one_input, with the accepted exceptions swallowed (the rest propagate: a crash)."""

    def run(data: bytes) -> None:
        try:
            one_input(data)
        except BaseException as exc:
            if not accepted(exc):
                raise

    return run


def main(one_input) -> None:
    import atheris

    os.environ.setdefault("HDF5_PLUGIN_PRELOAD", "::")
    soft, hard = resource.getrlimit(resource.RLIMIT_AS)
    if hard == resource.RLIM_INFINITY or hard > MEMORY_LIMIT:
        resource.setrlimit(resource.RLIMIT_AS, (MEMORY_LIMIT, hard))
    atheris.Setup(sys.argv, guarded(one_input))
    atheris.Fuzz()


def instrumented():
    """Instrument democli's own modules for coverage (numpy, h5py and pyarrow are C, not traced)."""
    try:
        import atheris
    except ImportError:  # replaying regressions needs no instrumentation
        import contextlib

        return contextlib.nullcontext()
    return atheris.instrument_imports(include=["democli"])
