"""Every stage on a quiet machine and next to one busy process (issue 18: at most 2.5x slower).

    python -m tools.bench_busy                       # synthetic scene, default thread policy, writes "busy"
    python -m tools.bench_busy --scene ../shared/data/tumbler --set num_threads=2 --no-write
    python -m tools.bench_busy --colour 100 --grouping 200 --no-write   # a quick look

``h2g-points run`` (supervise, colour, grouping, export, render levels) runs twice from an empty
folder, each in its own process: quietly, then with a competitor started first (a Python busy loop,
``python -c "while True: pass"``, at the same priority) that is stopped when the run ends. The
per-stage seconds are read from the run's ``work/meta.json``. The default scene is a synthetic
tabletop (16 views at 320x240, made once under ``--root``); the training stages run fewer iterations
than the defaults (``--colour``, ``--grouping``) so that a pair takes a few minutes, at the default
settings otherwise (``num_threads: 0``, the package's OpenMP spin bound). The quiet figure is only
quiet on an idle machine: the load average before each run is recorded.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import shutil
import subprocess
import sys
import time
from pathlib import Path

from tools.benchmarks_md import machine_line, update_section

GOAL = 2.5  # the largest slowdown of a stage next to one busy process
STAGES = ("supervise", "colour", "grouping", "export", "render_levels")


def _scene(root: Path, views: int, size: tuple[int, int]) -> Path:
    from h2g_points.scene.synth import make_synthetic_scene

    scene = root / "scene"
    if not (scene / "gt" / "synth.json").exists():
        if scene.exists():
            shutil.rmtree(scene)
        make_synthetic_scene(scene, preset="tabletop", views=views, size=size, oracle=True)
    return scene


def _competitor() -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", "while True: pass"])


def run_once(scene: Path, out: Path, overrides: list[str], busy: bool) -> dict:
    if out.exists():
        shutil.rmtree(out)
    sets = [a for o in overrides for a in ("--set", o)]
    cmd = [sys.executable, "-m", "h2g_points", "run", str(scene), "--out", str(out), *sets]
    env = dict(os.environ, H2G_PROGRESS="0")
    load0 = os.getloadavg()
    spin = _competitor() if busy else None
    try:
        if spin is not None:
            time.sleep(1.0)  # the competitor is running before the run looks at the machine
        t0 = time.perf_counter()
        proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
        wall = time.perf_counter() - t0
    finally:
        if spin is not None:
            spin.kill()
            spin.wait()
    if proc.returncode != 0:
        raise SystemExit(f"run failed ({proc.returncode}):\n{proc.stderr[-3000:]}")
    meta = json.loads((out / "work" / "meta.json").read_text())
    stages = {k.removesuffix("_s"): round(v, 2) for k, v in meta["timings"].items()}
    notes = [ln for ln in proc.stderr.splitlines() if "cores busy" in ln]
    return {
        "busy": busy,
        "wall_s": round(wall, 1),
        "stages_s": stages,
        "load_before": [round(v, 2) for v in load0],
        "thread_notes": notes[:3],
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--root", type=Path, default=Path("/tmp/h2g_bench_busy"))
    ap.add_argument("--scene", type=Path, default=None, help="a scene folder (default: synthetic)")
    ap.add_argument("--views", type=int, default=16)
    ap.add_argument("--size", default="320x240")
    ap.add_argument("--colour", type=int, default=500, help="colour iterations")
    ap.add_argument("--grouping", type=int, default=1500, help="grouping iterations")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config override")
    ap.add_argument("--no-write", action="store_true")
    args = ap.parse_args()
    args.root.mkdir(parents=True, exist_ok=True)
    w, h = (int(x) for x in args.size.split("x"))
    scene = args.scene or _scene(args.root, args.views, (w, h))
    overrides = [f"colour.iterations={args.colour}", f"grouping.iterations={args.grouping}", *args.set]
    runs = []
    for busy in (False, True):
        print(f"[{'busy' if busy else 'quiet'}] running", file=sys.stderr, flush=True)
        runs.append(run_once(scene, args.root / ("busy" if busy else "quiet"), overrides, busy))
        print(json.dumps(runs[-1]), file=sys.stderr, flush=True)
    quiet, busy = runs
    stages = [s for s in STAGES if s in quiet["stages_s"]]
    ratio = {s: round(busy["stages_s"][s] / max(quiet["stages_s"][s], 1e-6), 2) for s in stages}
    result = {"scene": str(scene), "overrides": overrides, "quiet": quiet, "busy": busy, "ratio": ratio}
    result["worst"] = max(ratio.values()) if ratio else None
    result["goal"] = GOAL
    print(json.dumps(result, indent=1))
    if not args.no_write:
        cmd = "python -m tools.bench_busy " + shlex.join(sys.argv[1:])
        md = [
            "## A busy machine: every stage quiet and next to one busy process",
            "",
            f"`{cmd.strip()}` on {machine_line()}, {time.strftime('%Y-%m-%d %H:%M')}.",
            f"`h2g-points run` with `{' '.join('--set ' + o for o in overrides)}`, once quietly (1-minute load "
            f"before: {quiet['load_before'][0]}) and once with a Python busy loop running beside it (load "
            f"before: {busy['load_before'][0]}); seconds per stage from `work/meta.json`. Goal: at most "
            f"{GOAL}x slower.",
            "",
            "| stage | quiet s | busy s | busy / quiet |",
            "|---|---|---|---|",
        ]
        for s in stages:
            md.append(f"| {s} | {quiet['stages_s'][s]} | {busy['stages_s'][s]} | {ratio[s]} |")
        md.append(f"| whole run (wall) | {quiet['wall_s']} | {busy['wall_s']} | "
                  f"{round(busy['wall_s'] / max(quiet['wall_s'], 1e-6), 2)} |")  # fmt: skip
        if busy["thread_notes"]:
            md += ["", "The busy run said: " + "; ".join(f"`{n}`" for n in busy["thread_notes"])]
        update_section("busy", "\n".join(md))
    return 0


if __name__ == "__main__":
    sys.exit(main())
