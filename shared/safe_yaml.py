"""YAML and JSON configuration text parsed with limits, so that a hostile file cannot hang a run.

PyYAML's ``safe_load`` refuses arbitrary objects but still accepts what hurts a harness: an
"alias bomb" (a few hundred bytes whose aliases expand to billions of items as soon as anything
walks the data), nesting deep enough to exhaust the recursion limit, keys that are not strings
(``1: x``, ``null: x``), and YAML 1.1 scalars (``1e6`` is a *string* there, ``yes`` a boolean,
``1:30`` the integer 90). :func:`parse_config_text` reads YAML with the YAML 1.2 core schema
(null, bool, int, float as YAML 1.2 and JSON read them), at most :data:`MAX_ALIASES` aliases,
:data:`MAX_DEPTH` levels of nesting and string keys only; :func:`read_config_file` adds a size
limit (:data:`MAX_BYTES`). Every refusal is a :class:`ConfigTextError` with the line.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any, ClassVar

import yaml
from yaml.composer import Composer
from yaml.nodes import MappingNode, Node, ScalarNode, SequenceNode

MAX_BYTES = 1 << 20
"""Largest configuration file read (a scenario is a few kB)."""
MAX_ALIASES = 64
"""Most aliases (``*name``) one document may use."""
MAX_DEPTH = 32
"""Deepest nesting of mappings and sequences."""
MAX_NODES = 100_000
"""Most values the document may hold once its aliases are expanded."""


class ConfigTextError(ValueError):
    """The text is not a configuration this harness will read; the message says why."""


# YAML 1.2 core schema (https://yaml.org/spec/1.2.2/#1032-tag-resolution).
_CORE_RESOLVERS: tuple[tuple[str, str, str], ...] = (
    ("tag:yaml.org,2002:null", r"^(?:~|null|Null|NULL|)$", "~nN"),
    ("tag:yaml.org,2002:bool", r"^(?:true|True|TRUE|false|False|FALSE)$", "tTfF"),
    ("tag:yaml.org,2002:int", r"^(?:[-+]?[0-9]+|0o[0-7]+|0x[0-9a-fA-F]+)$", "-+0123456789"),
    (
        "tag:yaml.org,2002:float",
        r"^(?:[-+]?(?:\.[0-9]+|[0-9]+(?:\.[0-9]*)?)(?:[eE][-+]?[0-9]+)?"
        r"|[-+]?\.(?:inf|Inf|INF)|\.(?:nan|NaN|NAN))$",
        "-+0123456789.",
    ),
)


class _Loader(yaml.SafeLoader):
    """SafeLoader with YAML 1.2 core scalars and limits on aliases, depth and keys."""

    yaml_implicit_resolvers: ClassVar[dict[str | None, list[tuple[str, re.Pattern[str]]]]] = {}

    def __init__(self, stream: str) -> None:
        super().__init__(stream)
        self._aliases = 0
        self._depth = 0

    def compose_node(self, parent: Node | None, index: Any) -> Node | None:
        if self.check_event(yaml.AliasEvent):
            self._aliases += 1
            if self._aliases > MAX_ALIASES:
                mark = self.peek_event().start_mark
                raise ConfigTextError(
                    f"line {mark.line + 1}: more than {MAX_ALIASES} aliases (*name); "
                    "write the values out"
                )
            return Composer.compose_node(self, parent, index)
        self._depth += 1
        try:
            if self._depth > MAX_DEPTH:
                mark = self.peek_event().start_mark
                raise ConfigTextError(
                    f"line {mark.line + 1}: nested deeper than {MAX_DEPTH} levels"
                )
            return Composer.compose_node(self, parent, index)
        finally:
            self._depth -= 1

    def get_single_node(self) -> Node | None:
        node = super().get_single_node()
        if node is not None and _expanded_size(node, {}) > MAX_NODES:
            raise ConfigTextError(f"more than {MAX_NODES} values once its aliases are expanded")
        return node

    def construct_mapping(self, node: Node, deep: bool = False) -> dict[Any, Any]:
        if isinstance(node, MappingNode):
            for key_node, _ in node.value:
                if not (isinstance(key_node, ScalarNode) and key_node.tag.endswith(":str")):
                    what = key_node.value if isinstance(key_node, ScalarNode) else "a collection"
                    shown = what if isinstance(what, str) and len(what) <= 40 else "..."
                    raise ConfigTextError(
                        f"line {key_node.start_mark.line + 1}: key {shown!r} is not a string "
                        "(quote it)"
                    )
        return super().construct_mapping(node, deep=deep)


def _expanded_size(node: Node, memo: dict[int, int]) -> int:
    """How many nodes ``node`` stands for with every alias expanded (an alias is the same
    node object again, so ``memo`` keeps this linear in the text)."""
    known = memo.get(id(node))
    if known is not None:
        return known
    size = 1
    if isinstance(node, SequenceNode):
        size += sum(_expanded_size(child, memo) for child in node.value)
    elif isinstance(node, MappingNode):
        size += sum(_expanded_size(k, memo) + _expanded_size(v, memo) for k, v in node.value)
    memo[id(node)] = size
    return size


for _tag, _pattern, _first in _CORE_RESOLVERS:
    _Loader.add_implicit_resolver(_tag, re.compile(_pattern), list(_first))


def _construct_int(loader: yaml.SafeLoader, node: Node) -> int:
    text = str(loader.construct_scalar(node))
    if text.startswith("0o"):
        return int(text[2:], 8)
    if text.startswith("0x"):
        return int(text[2:], 16)
    return int(text, 10)


def _construct_float(loader: yaml.SafeLoader, node: Node) -> float:
    text = str(loader.construct_scalar(node)).lower()
    if text.endswith(".inf"):
        return float("-inf") if text.startswith("-") else float("inf")
    if text == ".nan":
        return float("nan")
    return float(text)


_Loader.add_constructor("tag:yaml.org,2002:int", _construct_int)
_Loader.add_constructor("tag:yaml.org,2002:float", _construct_float)


def _json_depth_ok(text: str) -> bool:
    """True when no bracket nesting in ``text`` goes deeper than :data:`MAX_DEPTH` (a cheap
    upper bound: brackets inside strings are counted too, which only errs on the safe side)."""
    depth = 0
    for ch in text:
        if ch in "[{":
            depth += 1
            if depth > MAX_DEPTH:
                return False
        elif ch in "]}":
            depth -= 1
    return True


def parse_config_text(text: str, json_syntax: bool = False) -> Any:
    """Parse configuration text (YAML 1.2 core schema, or JSON) within the module's limits.

    Parameters
    ----------
    text : str
        The file's content.
    json_syntax : bool
        Parse as JSON (``.json`` files) instead of YAML.

    Raises
    ------
    ConfigTextError
        Too big, too deep, too many aliases, a key that is not a string, or not valid syntax.
    """
    if len(text) > MAX_BYTES:
        raise ConfigTextError(f"larger than {MAX_BYTES} bytes")
    if json_syntax:
        if not _json_depth_ok(text):
            raise ConfigTextError(f"nested deeper than {MAX_DEPTH} levels")
        try:
            return json.loads(text)
        except ValueError as exc:
            raise ConfigTextError(f"not valid JSON: {exc}") from exc
    loader = _Loader(text)
    try:
        return loader.get_single_data()
    except ConfigTextError:
        raise
    except yaml.YAMLError as exc:
        raise ConfigTextError(f"not valid YAML: {exc}") from exc
    except RecursionError:
        raise ConfigTextError(f"nested deeper than {MAX_DEPTH} levels") from None
    finally:
        loader.dispose()


def read_config_file(path: Path) -> str:
    """The text of ``path``, refusing files over :data:`MAX_BYTES` before reading them whole.

    Raises
    ------
    ConfigTextError
        Too large or not UTF-8.
    OSError
        The file cannot be opened or read.
    """
    with path.open("rb") as f:
        raw = f.read(MAX_BYTES + 1)
    if len(raw) > MAX_BYTES:
        raise ConfigTextError(f"larger than {MAX_BYTES} bytes")
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigTextError(f"not UTF-8 text (byte {exc.start})") from None
