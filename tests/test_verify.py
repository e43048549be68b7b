"""democli verify: a version is re-checked against its own manifest."""

from __future__ import annotations

from typer.testing import CliRunner

from democli.cli.app import app
from democli.pipeline import RunOptions
from democli.pipeline.validate import validate
from democli.verify import verify


def make_version(tmp_path, clean_sample):
    out = tmp_path / "v1"
    validate(clean_sample, out=out, run=RunOptions(workers=2, cache_dir=None))
    return out


def test_intact_version(tmp_path, clean_sample):
    out = make_version(tmp_path, clean_sample)
    result = verify(out)
    assert result.ok and result.checked == 53
    r = CliRunner().invoke(app, ["verify", str(out)])
    assert r.exit_code == 0 and r.output.endswith("53 files checked, intact\n")


def test_changed_missing_and_extra_files_are_reported(tmp_path, clean_sample):
    out = make_version(tmp_path, clean_sample)
    # Break the link first: the version's episode files share bytes with the input's.
    episode = out / "episodes" / "episode_000004.h5"
    data = bytearray(episode.read_bytes())
    episode.unlink()
    data[len(data) // 2] ^= 0xFF
    episode.write_bytes(bytes(data))
    (out / "episodes" / "episode_000007.h5").unlink()
    report = out / "reports" / "validate.json"
    report.write_text(report.read_text().replace('"checked": 50', '"checked": 49'))
    (out / "episodes" / "stray.h5").write_bytes(b"x")
    result = verify(out)
    assert result.changed == ["reports/validate.json", "episodes/episode_000004.h5"]
    assert result.missing == ["episodes/episode_000007.h5"]
    assert result.extra == ["episodes/stray.h5"]
    r = CliRunner().invoke(app, ["verify", str(out)])
    assert r.exit_code == 1
    assert "changed  episodes/episode_000004.h5\n" in r.output
    assert "missing  episodes/episode_000007.h5\n" in r.output
    assert "extra    episodes/stray.h5\n" in r.output


def test_version_from_a_multi_episode_source_verifies(tmp_path):
    from conftest import shared_data

    src = shared_data("rlds/bridge_debug")
    data = tmp_path / "bridge"
    import shutil

    shutil.copytree(src, data)
    (data / "contract.yaml").write_text(_infer(data))
    out = tmp_path / "v1"
    validate(data, out=out, run=RunOptions(workers=2, cache_dir=None))
    assert verify(out).ok
    shard = next((out / "sources").rglob("*train.tfrecord*"))
    blob = bytearray(shard.read_bytes())
    shard.unlink()
    blob[100] ^= 0xFF
    shard.write_bytes(bytes(blob))
    assert verify(out).changed == [shard.relative_to(out).as_posix()]


def _infer(folder):
    from democli.infer import infer_contract

    return infer_contract(folder).text


def test_an_edited_manifest_is_reported(tmp_path, clean_sample):
    import json

    out = make_version(tmp_path, clean_sample)
    manifest = json.loads((out / "dataset.json").read_text())
    manifest["episodes"][0]["frames"] += 1
    (out / "dataset.json").write_text(json.dumps(manifest))
    result = verify(out)
    assert result.changed == ["dataset.json"] and not result.missing and not result.extra
    r = CliRunner().invoke(app, ["verify", str(out)])
    assert r.exit_code == 1
    assert r.output.startswith("changed  dataset.json\n")


def test_an_export_is_verified_against_its_checksums(tmp_path, clean_sample):
    out = make_version(tmp_path, clean_sample)
    exp = tmp_path / "exp"
    r = CliRunner().invoke(app, ["export", str(out), "--to", "lerobot", "-o", str(exp), "-j", "0"])
    assert r.exit_code == 0, r.output
    result = verify(exp)
    assert result.ok and result.checked == sum(1 for p in exp.rglob("*") if p.is_file()) - 1
    r = CliRunner().invoke(app, ["verify", str(exp)])
    assert r.exit_code == 0 and r.output.endswith(" files checked, intact\n"), r.output
    data = next(exp.glob("data/**/*.parquet"))
    rel = data.relative_to(exp).as_posix()
    blob = bytearray(data.read_bytes())
    blob[len(blob) // 2] ^= 0xFF
    data.unlink()
    data.write_bytes(bytes(blob))
    (exp / "meta" / "stray.json").write_text("{}")
    (exp / "README.md").unlink()
    result = verify(exp)
    assert (result.changed, result.missing, result.extra) == ([rel], ["README.md"], ["meta/stray.json"])
    r = CliRunner().invoke(app, ["verify", str(exp)])
    assert r.exit_code == 1 and f"changed  {rel}\n" in r.output
