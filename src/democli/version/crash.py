"""The crash-test hooks: ``crash_point(NAME)`` marks a step of a writer where a test can stop it."""

from __future__ import annotations

import os
import signal

# The crash-test hook (tests/test_crash.py, docs/security.md): DEMOCLI_KILL_AT="POINT:N" makes
# this process SIGKILL itself the N-th time it reaches POINT, so a test can stop a run at an exact
# step (after N results merged, N files linked, during the manifest write, between the renames)
# instead of racing a timer. DEMOCLI_STOP_AT="POINT:N" sends SIGSTOP instead: the run freezes there
# (holding whatever it holds, e.g. OUT's lock) until the test sends SIGCONT. Unset, each costs one
# environment lookup per point.
KILL_ENV = "DEMOCLI_KILL_AT"
STOP_ENV = "DEMOCLI_STOP_AT"
_reached: dict[tuple[str, str], int] = {}


def crash_point(name: str) -> None:
    for env, sig in ((KILL_ENV, signal.SIGKILL), (STOP_ENV, signal.SIGSTOP)):
        spec = os.environ.get(env)
        if not spec:
            continue
        point, _, n = spec.rpartition(":")
        if point != name:
            continue
        _reached[env, name] = _reached.get((env, name), 0) + 1
        if str(_reached[env, name]) == n:
            os.kill(os.getpid(), sig)
