"""Q303: a train episode duplicated in the val split of the same version (split leakage)."""

from dedup_data import build
from democli.pipeline import RunOptions
from democli.pipeline.dedup import dedup
from democli.pipeline.validate import validate
from democli.version import read_manifest


def run(tmp_path):
    build(tmp_path / "raw", base=4, exact=1, near=0)
    (tmp_path / "raw" / "contract.yaml").write_bytes(
        (__import__("pathlib").Path(__file__).parents[2] / "contracts" / "tabletop-pick-place.yaml").read_bytes()
    )
    run_options = RunOptions(workers=1, cache_dir=None)
    validate(tmp_path / "raw", out=tmp_path / "v1", run=run_options)
    # A split assignment that puts the copy in val and its original in train.
    ids = [e["id"] for e in read_manifest(tmp_path / "v1")["episodes"]]
    splits = {i: ("val" if i == "zz_exact_0" else "train") for i in ids}
    from democli.pipeline import VersionPlan, resolve_contract, write_version
    from democli.formats import open_input

    inp = open_input(tmp_path / "v1")
    resolved = resolve_contract(inp, None, False)
    files = {e["source"]["path"]: tmp_path / "v1" / e["source"]["path"] for e in inp.manifest["episodes"]}
    plan = VersionPlan(
        "split",
        {},
        inp.manifest["name"],
        resolved,
        inp.manifest["episodes"],
        files,
        {"splits.json": {"episodes": splits}},
        None,
    )
    write_version(tmp_path / "v2", plan, False)
    report = dedup(tmp_path / "v2", run=run_options).report
    return report, [{"code": "Q303", "episode": "zz_exact_0", "key": None, "frames": None}]
