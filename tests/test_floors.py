"""The package's floors follow the data flow (issue 14): scene -> supervision -> train -> export ->
eval, with the pipeline on top; no stage imports a later stage (at module level or inside a
function)."""

from __future__ import annotations

import ast
from pathlib import Path

PKG = Path(__file__).resolve().parent.parent / "h2g_points"
STAGES = ["scene", "supervision", "train", "export", "eval"]  # in the order the data flows


def imported_packages(path: Path) -> set[str]:
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names = [node.module]
        elif isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        else:
            continue
        for name in names:
            parts = name.split(".")
            if parts[0] == "h2g_points" and len(parts) > 1:
                out.add(parts[1])
    return out


def test_no_stage_imports_a_later_stage():
    bad = []
    for k, stage in enumerate(STAGES):
        later = set(STAGES[k + 1 :]) | {"pipeline", "commands"}
        for path in sorted((PKG / stage).rglob("*.py")):
            for name in imported_packages(path) & later:
                bad.append(f"{path.relative_to(PKG.parent)} imports h2g_points.{name}")
    assert bad == []


def test_the_ground_floor_imports_no_stage():
    for floor in ("config", "utils", "render", "geometry"):
        for path in sorted((PKG / floor).rglob("*.py")):
            assert not imported_packages(path) & set(STAGES), path
