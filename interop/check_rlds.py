"""Load a democli RLDS export with tensorflow-datasets and compare every value with the source.

    python interop/check_rlds.py EXPORT SOURCE_VERSION

Runs in the rlds venv: ``tfds.builder_from_directory(...).as_dataset(split=...)`` for every split,
``tfds.builder(name, data_dir=EXPORT)`` and a ``train[:50%]`` slice; a downsampled or resized export
is compared with the source read as its export.json says, and tfds's declared shapes checked. Exit 1 names the key, episode
and frame of the first mismatch.
"""

import os
import sys

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from _common import run  # noqa: E402


def check_rate_and_size(out: str) -> None:
    """An export with --fps or --image-size: the shapes tfds declares and yields, and the rate in
    metadata.json, are what export.json records."""
    import json
    from pathlib import Path

    import tensorflow_datasets as tfds

    from democli.exporters.rlds import _dataset_dirs

    top = Path(out)
    doc = json.loads((top / "export.json").read_text())
    size = doc.get("image_size")
    if doc["rate"]["every"] == 1 and not size:
        return
    for ddir in _dataset_dirs(top):
        hz = json.loads((ddir / "metadata.json").read_text())["control_hz"]
        assert hz == doc["rate"]["fps"], f"{ddir}/metadata.json says {hz} Hz, the export {doc['rate']['fps']}"
        builder = tfds.builder_from_directory(str(ddir))
        obs = builder.info.features["steps"]["observation"]
        split = next(iter(builder.info.splits))
        episode = next(iter(tfds.as_numpy(builder.as_dataset(split=split).take(1))))
        for cam in (size or {}).get("cameras", {}):
            want = (*size["size"], 3)
            assert tuple(obs[cam].shape) == want, f"{cam}: tfds declares {obs[cam].shape}, the export says {want}"
            got = next(iter(episode["steps"]))["observation"][cam].shape
            assert tuple(got) == want, f"{cam}: tfds yields {got}"
        print(f"tensorflow-datasets reads {ddir}" + (f", cameras {size['size'][0]}x{size['size'][1]}" if size else ""))


if __name__ == "__main__":
    from democli.exporters.rlds import verify

    code = run("tensorflow-datasets", verify, sys.argv, __doc__)
    if code == 0:
        check_rate_and_size(sys.argv[1])
    sys.exit(code)
