"""What every consumer check shares: arguments, the call, the exit code."""

from __future__ import annotations

import json
import sys
from pathlib import Path


def run(name: str, check, argv: list[str], doc: str) -> int:
    if len(argv) != 3:
        print(doc, file=sys.stderr)
        return 2
    from democli.exporters import Mismatch

    out, source = Path(argv[1]), Path(argv[2])
    try:
        checked = check(out, source)
    except Mismatch as exc:
        print(f"FAIL {name}: {out}: {exc}", file=sys.stderr)
        return 1
    print(f"OK {name}: {out} equals {source}: {json.dumps(checked, sort_keys=True)}", flush=True)
    return 0
