"""robomimic: one HDF5 file, ``/data/demo_N/{obs/<key>, actions, ...}``, demos numbered from 0 or 1.

Each demo is an episode (locator ``demo_N``). ``obs/<key>`` is presented as
``observations/<key>`` and ``actions`` as ``actions/action``; native names are robomimic's
own (``obs/eef_pos``, ``actions``), which a contract's ``source:`` uses. Keys nested below
``obs/`` (MimicGen's ``obs/datagen_info/eef_pose``) are presented with dots
(``observations/datagen_info.eef_pose``) and reached by their path (``source: obs/datagen_info/eef_pose``). The file has no
clock: timestamps are derived from the contract's control rate (F210 says so once).
Metadata: ``/data@env_args`` (parsed), the demo's attributes, and the filter keys of
``mask/`` that list the demo. The facts for F208/F209: ``@total``, each demo's
``@num_samples`` and its action count, and the demo names each mask lists.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

from democli.formats.canonical import _h5py
from democli.formats.episode import Episode, EpisodeRef
from democli.formats.grouped import MappedH5Episode, group_arrays, plain, text_of
from democli.safepath import h5_open

DEMO_RE = re.compile(r"^demo_(\d+)$")
CLOCK = "timestamp_measured"  # a demo's measured seconds (democli's robomimic export): read as its clock


def _demos(h5py, f) -> list[str]:
    data = f["data"]
    names = [k for k in data.keys() if DEMO_RE.match(k) and isinstance(data[k], h5py.Group)]
    return sorted(names, key=lambda k: int(DEMO_RE.match(k).group(1)))


def _masks(h5py, f) -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    if "mask" in f and isinstance(f["mask"], h5py.Group):
        for key in sorted(f["mask"].keys()):
            dset = f["mask"][key]
            if isinstance(dset, h5py.Dataset):
                out[key] = [
                    plain(v) if not isinstance(v, bytes) else v.decode("utf-8", "replace") for v in dset[()].tolist()
                ]
    return out


def open_robomimic(root: Path, ref: EpisodeRef) -> Episode:
    h5py = _h5py()
    handle = h5_open(h5py, root / ref.path)
    try:
        demo = handle["data"][ref.locator]
        mapping, native = {}, {}
        if "obs" in demo and isinstance(demo["obs"], h5py.Group):
            mapping, native = group_arrays(h5py, demo["obs"], "obs", "observations", nested=True)
        if "actions" in demo:
            mapping["actions/action"] = f"{demo.name}/actions"
            native["actions"] = "actions/action"
        meta: dict = {"demo": ref.locator}
        env_args = text_of(handle["data"].attrs.get("env_args"))
        if env_args:
            try:
                meta["env_args"] = json.loads(env_args)
            except ValueError:
                meta["env_args"] = env_args
        for k in sorted(demo.attrs):
            meta[k] = plain(demo.attrs[k])
        meta["filter_keys"] = [k for k, demos in _masks(h5py, handle).items() if ref.locator in demos]
        for name in ("rewards", "dones"):
            if name in demo and isinstance(demo[name], h5py.Dataset):
                mapping[f"observations/{name}"] = f"{demo.name}/{name}"
                native[name] = f"observations/{name}"
        clock = CLOCK in demo and isinstance(demo[CLOCK], h5py.Dataset) and len(demo[CLOCK].shape) == 1
        if clock:
            mapping["timestamps"] = f"{demo.name}/{CLOCK}"
        episode = MappedH5Episode(
            ref,
            root / ref.path,
            mapping,
            native,
            json.dumps(meta, sort_keys=True, default=str),
            derived_clock=not clock,
            handle=handle,
        )
    except Exception:
        handle.close()
        raise
    episode._own = True
    return episode


def declared_count(value) -> int | str | None:
    """An attribute that declares a count (``@total``, ``@num_samples``): the whole number, or, when
    it is none (text, a list, NaN, 1e300, a boolean), its spelling cut short for F208 to name:
    never an int() of whatever the file holds (that was an internal error)."""
    if value is None:
        return None
    v = plain(value)
    if isinstance(v, list) and len(v) == 1:
        v = v[0]
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return repr(v)[:40]
    if isinstance(v, float) and not (v == v and abs(v) < 2**63 and v.is_integer()):
        return repr(v)[:40]
    return int(v)


def inspect_robomimic(file_path: Path) -> dict:
    h5py = _h5py()
    with h5_open(h5py, file_path) as f:
        demos = _demos(h5py, f)
        total = f["data"].attrs.get("total")
        clocked = bool(demos) and all(CLOCK in f["data"][d] for d in demos)
        facts = {
            "format": "robomimic",
            "derived_clock": not clocked,
            "demos": demos,
            "total": declared_count(total),
            "num_samples": {},
            "actions": {},
            "masks": _masks(h5py, f),
        }
        for d in demos:
            g = f["data"][d]
            n = g.attrs.get("num_samples")
            facts["num_samples"][d] = declared_count(n)
            if "actions" in g and isinstance(g["actions"], h5py.Dataset):
                facts["actions"][d] = int(g["actions"].shape[0]) if g["actions"].shape else 0
    return facts


def list_robomimic(file_path: Path, one_file: bool):
    from democli.formats import Listing

    facts = inspect_robomimic(file_path)
    refs = tuple(EpisodeRef(d, "", d, "robomimic") for d in facts["demos"])
    return Listing(refs, facts=facts)


def _reader():
    from democli.formats import Reader

    return Reader("robomimic", open_robomimic, list_robomimic)


READER = _reader()
