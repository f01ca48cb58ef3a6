"""The house's layout: arrows point one way (controller → hal → firmware_sim → estimator),
read from the imports themselves (every import statement, function-level ones included),
and the README's folder table names every module there is and none that is gone."""

from __future__ import annotations

import ast
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
ROOMS = ("estimator", "firmware_sim", "hal", "controller")  # lowest first
# what the physics may import besides the standard library: numpy, scipy, numba (compiled)
PHYSICS_LIBRARIES = {"numpy", "scipy", "numba"}


def _imports(path: Path) -> list[tuple[int, str]]:
    """(line, top-level package) of every import in a module."""
    found: list[tuple[int, str]] = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name.split(".")[0]) for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.append((node.lineno, node.module.split(".")[0]))
    return found


def _modules(room: str) -> list[Path]:
    return sorted((ROOT / room).rglob("*.py"))


@pytest.mark.parametrize("room", ROOMS[:-1])
def test_no_room_imports_a_room_above_it(room: str) -> None:
    above = set(ROOMS[ROOMS.index(room) + 1 :])
    wrong = [
        f"{path.relative_to(ROOT)}:{line} imports {package}"
        for path in _modules(room)
        for line, package in _imports(path)
        if package in above
    ]
    assert not wrong, wrong


def test_the_physics_imports_only_numbers_libraries() -> None:
    allowed = PHYSICS_LIBRARIES | set(sys.stdlib_module_names) | {"estimator", "__future__"}
    wrong = [
        f"{path.relative_to(ROOT)}:{line} imports {package}"
        for path in _modules("estimator")
        for line, package in _imports(path)
        if package not in allowed
    ]
    assert not wrong, wrong


def test_the_checker_sees_a_wrong_arrow(tmp_path: Path) -> None:
    """The import reader finds function-level and from-imports alike."""
    module = tmp_path / "m.py"
    module.write_text("import os\n\ndef f():\n    from controller.config import x\n")
    assert _imports(module) == [(1, "os"), (4, "controller")]


def _readme_table() -> dict[str, str]:
    """The README's folder table: folder → its row's text."""
    rows = {}
    for line in (ROOT / "README.md").read_text().splitlines():
        match = re.match(r"^\| `([a-z_]+)/` \| (.*) \|$", line)
        if match:
            rows[match.group(1)] = match.group(2)
    return rows


def test_the_readme_folder_table_matches_the_tree() -> None:
    rows = _readme_table()
    tracked = subprocess.run(
        ["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True, timeout=60
    ).stdout.split()
    folders = {path.split("/")[0] for path in tracked if "/" in path and not path.startswith(".")}
    assert set(rows) == folders, (sorted(rows), sorted(folders))
    for room in (*ROOMS, "bench", "tests"):
        text = rows[room]
        named = set(re.findall(r"`([A-Za-z0-9_/]+\.(?:py|dbc))`", text))
        files = {
            str(p.relative_to(ROOT / room))
            for p in (ROOT / room).rglob("*")
            if p.suffix in (".py", ".dbc")
        }
        assert named <= files, f"{room}/: the README names what is not there: {named - files}"
        present = {f for f in files if Path(f).name not in ("__init__.py", "__main__.py")}
        if room == "tests":
            present = {p for p in present if not p.startswith("test_")}  # the tests are many
        assert present <= named, f"{room}/: the README does not name {sorted(present - named)}"
    docs = {p.name for p in (ROOT / "docs").glob("*.md")}
    named_docs = set(re.findall(r"`([a-z_]+\.md)`", rows["docs"]))
    assert named_docs == docs, (named_docs, docs)
