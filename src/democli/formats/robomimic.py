"""robomimic: one HDF5 file, ``/data/demo_N/{obs/<key>, actions, ...}``, demos numbered from 0 or 1.

Each demo is an episode (locator ``demo_N``). ``obs/<key>`` is presented as
``observations/<key>``, ``actions`` as ``actions/action`` and the per-step ``rewards`` and ``dones``
as ``steps/reward`` and ``steps/done`` (what they are: no contract key, no check's input, carried
by the exports that hold them); native names are robomimic's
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
from democli.formats.episode import Episode, EpisodeRef, step_signal
from democli.formats.grouped import (
    MappedH5Episode,
    episode_groups,
    external_episode,
    group_arrays,
    hard_child,
    plain,
    text_of,
)
from democli.safepath import h5_open

DEMO_RE = re.compile(r"^demo_(\d+)$")
CLOCK = "timestamp_measured"  # a demo's measured seconds (democli's robomimic export): read as its clock


def _demos(h5py, f) -> list[str]:
    data = f["data"]
    names = episode_groups(h5py, data, [k for k in data.keys() if DEMO_RE.match(k)])
    return sorted(names, key=lambda k: int(DEMO_RE.match(k).group(1)))


def _masks(h5py, f) -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    masks = hard_child(h5py, f, "mask")
    if isinstance(masks, h5py.Group):
        for key in sorted(masks.keys()):
            dset = hard_child(h5py, masks, key)
            if isinstance(dset, h5py.Dataset):
                out[key] = [
                    plain(v) if not isinstance(v, bytes) else v.decode("utf-8", "replace") for v in dset[()].tolist()
                ]
    return out


def open_robomimic(root: Path, ref: EpisodeRef) -> Episode:
    h5py = _h5py()
    handle = h5_open(h5py, root / ref.path)
    try:
        outside = external_episode(h5py, handle, handle["data"], ref.locator, ref, root / ref.path)
        if outside is not None:
            outside._own = True
            return outside
        demo = hard_child(h5py, handle["data"], ref.locator)
        if not isinstance(demo, h5py.Group):
            raise KeyError(f"/data/{ref.locator} is not a group of this file")
        mapping, native = {}, {}
        obs = hard_child(h5py, demo, "obs")
        if isinstance(obs, h5py.Group):
            mapping, native = group_arrays(h5py, obs, "obs", "observations", nested=True)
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
        for name in sorted(demo.keys()):  # rewards, dones: per-step signals, never observations
            path = step_signal(name)
            if path is not None and path not in mapping and isinstance(hard_child(h5py, demo, name), h5py.Dataset):
                mapping[path] = f"{demo.name}/{name}"
                native[name] = path
        stamps = hard_child(h5py, demo, CLOCK)
        clock = isinstance(stamps, h5py.Dataset) and len(stamps.shape) == 1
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
        groups = {d: hard_child(h5py, f["data"], d) for d in demos}  # None: an external link (F103)
        clocked = bool(demos) and all(g is not None and CLOCK in g for g in groups.values())
        facts = {
            "format": "robomimic",
            "derived_clock": not clocked,
            "demos": demos,
            "total": declared_count(total),
            "num_samples": {},
            "actions": {},
            "masks": _masks(h5py, f),
        }
        for d, g in groups.items():
            if g is None:
                continue
            n = g.attrs.get("num_samples")
            facts["num_samples"][d] = declared_count(n)
            actions = hard_child(h5py, g, "actions")
            if isinstance(actions, h5py.Dataset):
                facts["actions"][d] = int(actions.shape[0]) if actions.shape else 0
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
