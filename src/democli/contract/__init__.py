"""The observation-action contract: a typed model, a strict loader, a canonical hash.

One module per concern:

- ``model``: the frozen dataclasses (``Contract``, ``KeySpec``, ``AnnotationSpec`` ...), the
  normalised form ``to_dict`` and the ``sha256`` over it.
- ``nodes``: reading — ``load_contract`` / ``parse_contract``; the YAML composed into nodes so
  each value keeps its line and each ``ContractError`` names file, line and field.
- ``schema``: each field checked (type, choices, bounds, declared keys) and built into the model.
- ``defaults``: every default, once, by its dotted YAML path; the model and the schema read it.

Import from ``democli.contract``; the names below are its interface.
"""

from __future__ import annotations

from democli.contract.defaults import CAMERA_DEFAULTS, DEFAULTS, SUBTASKS
from democli.contract.model import (
    ACTION_TYPES,
    DTYPES,
    KINDS,
    NORMALIZE_POLICIES,
    SEVERITIES,
    AnnotationSpec,
    Contract,
    KeySpec,
    PositionRef,
    Quaternion,
    SuccessCriterion,
)
from democli.contract.nodes import MAX_CONTRACT_BYTES, MAX_NODES, load_contract, parse_contract
from democli.contract.schema import CODE_RE, KEY_RE, NAME_HELP, SLICE_RE, VERSION_RE

__all__ = [
    "ACTION_TYPES",
    "CAMERA_DEFAULTS",
    "CODE_RE",
    "DEFAULTS",
    "DTYPES",
    "KEY_RE",
    "KINDS",
    "MAX_CONTRACT_BYTES",
    "MAX_NODES",
    "NAME_HELP",
    "NORMALIZE_POLICIES",
    "SEVERITIES",
    "SLICE_RE",
    "SUBTASKS",
    "VERSION_RE",
    "AnnotationSpec",
    "Contract",
    "KeySpec",
    "PositionRef",
    "Quaternion",
    "SuccessCriterion",
    "load_contract",
    "parse_contract",
]
