"""The house's map (docs/architecture.md) against the house: the rooms of ``hil/`` are its
folders, in the order of the import contract that ``lint-imports`` enforces, each says what
it owns and may import, and no class of the harness grows past 300 lines."""

from __future__ import annotations

import ast
import re
import tomllib
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
HIL = REPO / "hil"
TOP_MODULES = {"__init__.py", "__main__.py", "cli.py"}
DATA_FOLDERS = {"scenarios"}  # the built-in scenario files: YAML, no code


def _doc_rooms() -> list[str]:
    """The rooms of the map's table, in its order (rows whose first cell is `hil/NAME/`)."""
    text = (REPO / "docs" / "architecture.md").read_text(encoding="utf-8")
    section = text.split("## The map of the house", 1)[1].split("\n## ", 1)[0]
    return re.findall(r"^\| `hil/([a-z_]+)/` \|", section, re.M)


def _folder_rooms() -> set[str]:
    return {p.parent.name for p in HIL.glob("*/__init__.py")}


def _contract(contract_id: str) -> dict[str, object]:
    cfg = tomllib.loads((REPO / "pyproject.toml").read_text(encoding="utf-8"))
    contracts = cfg["tool"]["importlinter"]["contracts"]
    return next(c for c in contracts if c["id"] == contract_id)


def test_the_map_lists_every_room_and_only_rooms() -> None:
    rooms = _doc_rooms()
    assert rooms, "docs/architecture.md has no table of rooms under 'The map of the house'"
    assert len(rooms) == len(set(rooms)), rooms
    assert set(rooms) == _folder_rooms()


def test_the_map_is_in_the_order_the_contract_enforces() -> None:
    rooms = _contract("rooms")
    assert rooms["exhaustive"] is True and rooms["containers"] == ["hil"]
    layered: list[str] = []
    for layer in rooms["layers"]:  # type: ignore[attr-defined]
        layered += [name.strip() for name in re.split(r"[|:]", layer)]
    assert layered[:2] == ["__main__", "cli"]
    assert _doc_rooms() == layered[2:]


def test_nothing_but_rooms_at_the_top_of_hil() -> None:
    modules = {p.name for p in HIL.glob("*.py")}
    assert modules == TOP_MODULES
    folders = {p.name for p in HIL.iterdir() if p.is_dir() and p.name != "__pycache__"}
    assert folders - _folder_rooms() == DATA_FOLDERS
    assert not list((HIL / "scenarios").glob("*.py"))


def test_every_room_says_what_it_owns_and_may_import() -> None:
    for room in sorted(_folder_rooms()):
        doc = ast.get_docstring(ast.parse((HIL / room / "__init__.py").read_text("utf-8")))
        assert doc and doc.startswith(f"{room}: "), f"hil/{room}/__init__.py: no docstring"
        assert "May import:" in doc, f"hil/{room}/__init__.py does not say what it may import"


def test_no_class_of_the_harness_over_300_lines() -> None:
    long = []
    for path in sorted(HIL.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.ClassDef):
                n = (node.end_lineno or node.lineno) - node.lineno + 1
                if n > 300:
                    long.append(f"{path.relative_to(REPO)}:{node.lineno} {node.name} ({n} lines)")
    assert not long, long


def test_service_wiring_read_from_the_sources_is_the_classes() -> None:
    """services.registry.service_wiring reads INPUTS/OUTPUTS/SAME_TICK/PREV_TICK from each
    service's source (hil keys needs them without the numerics): the same as the classes."""
    from services.registry import WIRING_FIELDS, service_class, service_wiring
    from shared.names import SERVICES

    for name in SERVICES:
        cls = service_class(name)
        assert service_wiring(name) == {f: tuple(getattr(cls, f)) for f in WIRING_FIELDS}
