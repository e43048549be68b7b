"""Load a democli robomimic export with robomimic's SequenceDataset and compare every value.

    python interop/check_robomimic.py EXPORT SOURCE_VERSION

Runs in the robomimic venv: SequenceDataset with each filter key (train, valid, test), every
sample compared with the source, then a DataLoader batch (frame_stack 2, seq_length 4) whose
shapes are checked. Exit 1 names the key, episode and frame of the first mismatch.
"""

import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from _common import run  # noqa: E402

if __name__ == "__main__":
    from democli.exporters.robomimic import verify

    sys.exit(run("robomimic", verify, sys.argv, __doc__))
