"""Reading a contract: the YAML composed into nodes first, so that every value keeps its line and
every error (a ContractError) names file, line and field; duplicate keys refused (YAML silently
keeps the last one), aliases expanded under a budget (an alias bomb is refused, not expanded).
``load_contract`` and ``parse_contract`` are the entry points; the schema turns the values into
the model."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import yaml

from democli.contract.model import Contract
from democli.contract.schema import Schema
from democli.errors import ContractError

MAX_CONTRACT_BYTES = 1_000_000
MAX_NODES = 100_000


class Nodes:
    """Turns composed YAML nodes into Python values, remembering each value's line."""

    def __init__(self, path: str | None):
        self.path = path
        self.lines: dict[str, int] = {}
        self.visited = 0
        self._scalars = yaml.constructor.SafeConstructor()

    def fail(self, message: str, node: yaml.Node | None, dotted: str | None) -> ContractError:
        line = node.start_mark.line + 1 if node is not None else None
        return ContractError(message, path=self.path, line=line, field=dotted or None)

    def value(self, node: yaml.Node, dotted: str) -> Any:
        self.visited += 1
        if self.visited > MAX_NODES:
            raise self.fail(
                f"more than {MAX_NODES} values after expanding aliases; a contract is a short file (alias bomb?)",
                node,
                None,
            )
        self.lines.setdefault(dotted, node.start_mark.line + 1)
        if isinstance(node, yaml.MappingNode):
            out: dict[str, Any] = {}
            for key_node, value_node in node.value:
                if not isinstance(key_node, yaml.ScalarNode):
                    raise self.fail("mapping keys must be plain scalars", key_node, dotted)
                key = self._scalar(key_node, dotted)
                if not isinstance(key, (str, int, float, bool)) or key is None:
                    raise self.fail("mapping keys must be plain scalars", key_node, dotted)
                key = str(key)
                child = f"{dotted}.{key}" if dotted else key
                if key in out:
                    raise self.fail(f"duplicate key {key!r}", key_node, child)
                out[key] = self.value(value_node, child)
            return out
        if isinstance(node, yaml.SequenceNode):
            return [self.value(item, f"{dotted}[{i}]") for i, item in enumerate(node.value)]
        return self._scalar(node, dotted)

    def _scalar(self, node: yaml.Node, dotted: str | None) -> Any:
        try:
            return self._scalars.construct_object(node)
        except yaml.YAMLError as exc:  # an unknown tag (!python/object, !0): never constructed
            problem = getattr(exc, "problem", None) or str(exc)
            raise self.fail(f"cannot read this value: {problem}", node, dotted) from None
        except ValueError:  # Python refuses int() of over 4300 digits: no contract value is that long
            raise self.fail(
                f"a number of {len(str(node.value))} digits; a contract's numbers are short", node, dotted
            ) from None


def parse_contract(text: str, path: str | None = None) -> Contract:
    """Parse contract text; every failure is a ContractError naming file, line and field."""
    nodes = Nodes(path)
    try:
        return _parse(nodes, text, path)
    except RecursionError:  # YAML's composer recurses once per level: [[[[...]]]] 50,000 deep
        raise ContractError("nested too deeply; a contract is a few levels of mappings and lists", path=path) from None


def _parse(nodes: Nodes, text: str, path: str | None) -> Contract:
    try:
        root = yaml.compose(text, Loader=yaml.SafeLoader)
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark or exc.context_mark
        line = mark.line + 1 if mark is not None else None
        problem = exc.problem or exc.context or "invalid YAML"
        if (
            exc.context
            and exc.context_mark is not None
            and exc.problem_mark is not None
            and exc.context_mark.line != exc.problem_mark.line
        ):
            problem += f" ({exc.context} started on line {exc.context_mark.line + 1})"
        raise ContractError(f"YAML syntax error: {problem}", path=path, line=line) from None
    except yaml.YAMLError as exc:
        raise ContractError(f"YAML syntax error: {exc}", path=path) from None
    if root is None:
        raise ContractError("the contract is empty", path=path, line=1)
    raw = nodes.value(root, "")
    return Schema(nodes.path, nodes.lines).contract(raw, path)


def load_contract(path: str | Path) -> Contract:
    """The contract in the file at path. Only a regular file is read (a FIFO or /dev/zero is
    refused at once, not read), and at most MAX_CONTRACT_BYTES + 1 of its bytes."""
    from democli.safepath import FileTooLarge, NotRegularFile, read_regular

    shown = str(path)
    try:
        data = read_regular(path, MAX_CONTRACT_BYTES, follow_symlinks=True, what="contract")
    except FileTooLarge:
        raise ContractError(
            f"over {MAX_CONTRACT_BYTES} bytes; a contract is at most {MAX_CONTRACT_BYTES}", path=shown
        ) from None
    except NotRegularFile as exc:
        if os.path.isdir(path):
            raise ContractError("is a folder, not a contract file", path=shown) from None
        raise ContractError(exc.message.split(": ", 1)[-1], path=shown, hint=exc.hint) from None
    except FileNotFoundError:
        raise ContractError("no such file", path=shown) from None
    except IsADirectoryError:
        raise ContractError("is a folder, not a contract file", path=shown) from None
    except OSError as exc:
        raise ContractError(f"cannot read: {exc.strerror}", path=shown) from None
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = data[: exc.start].count(b"\n") + 1
        raise ContractError("not UTF-8 text", path=shown, line=line) from None
    return parse_contract(text, shown)
