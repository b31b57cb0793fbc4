"""Helpers of the reliability tests (test_reliability.py, test_faults.py)."""

from __future__ import annotations

from pathlib import Path


def leftovers(root: Path) -> list[str]:
    """Temporary files and staging folders under ``root`` (none may survive a run)."""
    root = Path(root)
    if not root.exists():
        return []
    return sorted(
        str(p.relative_to(root))
        for p in root.rglob("*")
        if p.name.startswith(".") and (".tmp" in p.name or "probe" in p.name)
    )


def one_error_line(err: str) -> str:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert lines[0].startswith("h2g-points: error: ") and "Traceback" not in err, err
    return lines[0]
