"""The scripts under tools/ use the package's public API only and run as ``python -m tools.NAME``."""

from __future__ import annotations

import ast
from pathlib import Path

TOOLS = Path(__file__).resolve().parent.parent / "tools"


def test_tools_import_no_private_names_and_touch_no_sys_path():
    bad = []
    for path in sorted(TOOLS.glob("*.py")):
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("h2g_points"):
                names = [node.module, *(a.name for a in node.names)]
                bad += [f"{path.name}: {n}" for n in names if any(p.startswith("_") for p in n.split("."))]
            if isinstance(node, ast.Attribute) and node.attr == "path":
                if isinstance(node.value, ast.Name) and node.value.id == "sys":
                    bad.append(f"{path.name}: sys.path")
    assert not bad, bad
    assert len(list(TOOLS.glob("*.py"))) > 10
