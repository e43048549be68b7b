"""Load a democli RLDS export with tensorflow-datasets and compare every value with the source.

    python interop/check_rlds.py EXPORT SOURCE_VERSION

Runs in the rlds venv: ``tfds.builder_from_directory(...).as_dataset(split=...)`` for every split,
``tfds.builder(name, data_dir=EXPORT)`` and a ``train[:50%]`` slice. Exit 1 names the key, episode
and frame of the first mismatch.
"""

import os
import sys

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from _common import run  # noqa: E402

if __name__ == "__main__":
    from democli.exporters.rlds import verify

    sys.exit(run("tensorflow-datasets", verify, sys.argv, __doc__))
