"""append: a new batch joins a version; a later split keeps every old assignment."""

from __future__ import annotations

import json

import pytest

from democli.errors import InputError
from democli.pipeline import RunOptions
from democli.pipeline.append import append
from democli.pipeline.split import split
from democli.pipeline.validate import validate
from democli.synth import synthesize


def test_append_then_split_keeps_old_assignments(tmp_path, clean_sample):
    run = RunOptions(workers=2, cache_dir=tmp_path / "cache")
    v1, v2 = tmp_path / "v1", tmp_path / "v2-split"
    validate(clean_sample, out=v1, run=run)
    split(v1, out=v2, run=run)
    old = json.loads((v2 / "splits.json").read_text())["episodes"]

    batch = tmp_path / "batch"
    synthesize(batch, episodes=12, seed=77)
    with pytest.raises(InputError, match="(?s)already in .*pass --id-prefix"):
        append(v2, batch, out=tmp_path / "nope", run=run)
    v3, v4 = tmp_path / "v3-append", tmp_path / "v4-split"
    result = append(v2, batch, out=v3, id_prefix="b2__", run=run)
    assert len(result.added) == 12 and all(i.startswith("b2__") for i in result.added)
    manifest = json.loads((v3 / "dataset.json").read_text())
    assert len(manifest["episodes"]) == 62 and manifest["stage"]["command"] == "append"
    assert manifest["parent"]["path"] == "../v2-split"
    split(v3, out=v4, run=run)
    new = json.loads((v4 / "splits.json").read_text())["episodes"]
    assert all(new[i] == s for i, s in old.items()), "an old episode changed split"
    assert {i for i in new if i.startswith("b2__")} == set(result.added)
