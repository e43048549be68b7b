"""Layout checks of the exports whose consumers are not on a package registry (ACT,
diffusion_policy): each against its loader's expectations, value by value.

    python interop/check_layouts.py EXPORTS_FOLDER SOURCE_VERSION

EXPORTS_FOLDER holds ``act/`` and ``diffusion-policy/`` (as ``make interop-data`` writes them).
Layout-checked, not consumer-verified.
"""

import os
import sys
from pathlib import Path

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from _common import run  # noqa: E402

if __name__ == "__main__":
    from democli.exporters import act, diffusion_policy

    if len(sys.argv) != 3:
        print(__doc__, file=sys.stderr)
        sys.exit(2)
    root, source = Path(sys.argv[1]), sys.argv[2]
    code = run("act layout", act.check_layout, ["", str(root / "act"), source], __doc__)
    code = code or run(
        "diffusion-policy layout", diffusion_policy.check_layout, ["", str(root / "diffusion-policy"), source], __doc__
    )
    sys.exit(code)
