"""Keep BENCHMARKS.md up to date: every benchmark script owns one section between markers.

    from tools.benchmarks_md import update_section   # tools/ is on sys.path when a tool runs
    update_section("rasterize", markdown_text)

The file is locked while it is rewritten (several benchmarks may run at once) and written atomically.
"""

from __future__ import annotations

import fcntl
import os
from pathlib import Path

PATH = Path(__file__).resolve().parent.parent / "BENCHMARKS.md"
HEADER = (
    "# Benchmarks\n\n"
    "Every figure here was printed by a script under `tools/` (each prints JSON); the section says\n"
    "which command made it, on which machine and when. Rerun the command to refresh its section.\n"
)


def update_section(name: str, markdown: str, path: Path = PATH) -> None:
    begin, end = f"<!-- bench:{name} -->", f"<!-- /bench:{name} -->"
    block = f"{begin}\n{markdown.rstrip()}\n{end}"
    lock = path.with_suffix(".lock")
    with open(lock, "w") as lf:
        fcntl.flock(lf, fcntl.LOCK_EX)
        text = path.read_text() if path.exists() else HEADER
        if begin in text and end in text:
            pre, rest = text.split(begin, 1)
            _, post = rest.split(end, 1)
            text = pre + block + post
        else:
            text = text.rstrip() + "\n\n" + block + "\n"
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        tmp.write_text(text)
        os.replace(tmp, path)
    try:
        lock.unlink()
    except FileNotFoundError:
        pass


def machine_line() -> str:
    import platform

    try:
        import torch

        tv = torch.__version__
        threads = torch.get_num_threads()
    except ImportError:  # pragma: no cover
        tv, threads = "n/a", 0
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return (
        f"{cpu}, {os.cpu_count()} cores, torch {tv} ({threads} threads), Python {platform.python_version()}"
    )
