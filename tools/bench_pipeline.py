"""End-to-end wall time of the project's main jobs: ``h2g-points run`` on the tumbler scene at the
default settings and ``h2g-points demo`` / ``demo --quick``; the goals are issue 18's: 5 minutes,
2 minutes and 40 s on 2 cores (before: 15, 10 and 2 minutes).

    python -m tools.bench_pipeline                              # all three, writes the "pipeline" section
    python -m tools.bench_pipeline --jobs quick --no-write
    python -m tools.bench_pipeline --jobs tumbler --set num_threads=1
    python -m tools.bench_pipeline --jobs phone                 # writes the "pipeline_phone" section

``phone`` is issue 18's large-photo case: 56 photos of phone size (1920x1440 pixels, as many as
1440x1920) run end to end in <= 10 minutes. No such scene ships, so the job makes one from the
tumbler (real photos with a COLMAP model): 56 of its 77 photos, evenly spaced in name order, scaled
up 2.4x (bicubic; JPEG quality 95) with the cameras and the 2D observations scaled alike, written
under ``--root`` once (``phone_scene``) and run with ``scene.skip_missing: true`` so that the 21
left-out photos of the model are skipped. The scaled photos hold no more detail than the originals;
what the job measures is what the pixel count costs (decoding, the working resolution, the
per-pixel stages and the renders at the photos' own size).

Each job runs in its own process from an empty folder under ``--root`` (default
/tmp/h2g_bench_pipeline); the per-stage seconds are read from what the job writes
(``work/meta.json``; the demo's report table), the peak resident memory of the job's process from
``os.wait4``, and the load average before and after is recorded because
the machine may be shared.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shlex
import shutil
import subprocess
import sys
import time
from pathlib import Path

from tools.benchmarks_md import machine_line, update_section

REPO = Path(__file__).resolve().parent.parent
TUMBLER = REPO.parent / "shared" / "data" / "tumbler"
GOALS = {"tumbler": 5 * 60, "demo": 2 * 60, "quick": 40, "phone": 10 * 60}  # issue 18
PHONE = {"photos": 56, "scale": 2.4}  # 800x600 -> 1920x1440


def _cli() -> list[str]:
    return [sys.executable, "-m", "h2g_points"]


def _demo_timings(report: Path) -> dict:
    """Rows ``| stage | seconds |`` of the report's timing table."""
    out = {}
    for m in re.finditer(r"^\| (\w+) \| ([0-9.]+) \|$", report.read_text(), re.M):
        out[m.group(1)] = float(m.group(2))
    return out


def make_phone_scene(root: Path, photos: int = PHONE["photos"], scale: float = PHONE["scale"]) -> Path:
    """The ``phone`` job's scene under ``root``: ``photos`` of the tumbler's, scaled by ``scale``
    (made once; a half-made one is made again)."""
    import cv2
    import pycolmap

    scene = root / "phone_scene"
    if (scene / "done").exists():
        return scene
    if scene.exists():
        shutil.rmtree(scene)
    tmp = root / "phone_scene.partial"
    if tmp.exists():
        shutil.rmtree(tmp)
    (tmp / "images").mkdir(parents=True)
    rec = pycolmap.Reconstruction(str(TUMBLER / "sparse" / "0"))
    for cam in rec.cameras.values():
        cam.rescale(round(cam.width * scale), round(cam.height * scale))
    for img in rec.images.values():
        for p in img.points2D:
            p.xy = p.xy * scale
    names = sorted((img.name for img in rec.images.values()), key=lambda n: (len(n), n))
    keep = [names[round(i * (len(names) - 1) / max(1, photos - 1))] for i in range(photos)]
    for name in keep:
        im = cv2.imread(str(TUMBLER / "images" / name), cv2.IMREAD_COLOR)
        big = cv2.resize(im, None, fx=scale, fy=scale, interpolation=cv2.INTER_CUBIC)
        cv2.imwrite(str(tmp / "images" / name), big, [cv2.IMWRITE_JPEG_QUALITY, 95])
    (tmp / "sparse" / "0").mkdir(parents=True)
    rec.write(str(tmp / "sparse" / "0"))
    (tmp / "done").write_text(f"{len(keep)} photos of {TUMBLER}, scaled {scale}x\n")
    tmp.rename(scene)
    return scene


def run_job(name: str, root: Path, overrides: list[str]) -> dict:
    out = root / name
    if out.exists():
        shutil.rmtree(out)
    sets = [a for o in overrides for a in ("--set", o)]
    if name == "tumbler":
        cmd = [*_cli(), "run", str(TUMBLER), "--out", str(out), *sets]
    elif name == "phone":
        scene = make_phone_scene(root)
        cmd = [*_cli(), "run", str(scene), "--out", str(out), "--set", "scene.skip_missing=true", *sets]
    elif name == "demo":
        cmd = [*_cli(), "demo", "--out", str(out), *sets]
    else:
        cmd = [*_cli(), "demo", "--quick", "--out", str(out), *sets]
    env = dict(os.environ, H2G_PROGRESS="0")
    load0 = os.getloadavg()
    t0 = time.perf_counter()
    log = root / f"{name}.log"
    with open(log, "w") as fh:
        proc = subprocess.Popen(cmd, env=env, stdout=fh, stderr=subprocess.STDOUT)
        _, status, usage = os.wait4(proc.pid, 0)  # this child's own peak memory
    wall = time.perf_counter() - t0
    code = os.waitstatus_to_exitcode(status)
    if code != 0:
        raise SystemExit(f"{name}: exit {code}\n{log.read_text()[-3000:]}")
    row = {
        "job": name,
        "command": " ".join(["h2g-points", *cmd[3:]]).replace(str(out), f"<root>/{name}"),
        "wall_s": round(wall, 1),
        "goal_s": GOALS[name],
        "peak_rss_mb": round(usage.ru_maxrss / 1024, 1),
        "load_before": [round(v, 2) for v in load0],
        "load_after": [round(v, 2) for v in os.getloadavg()],
    }
    if name in ("tumbler", "phone"):
        meta = json.loads((out / "work" / "meta.json").read_text())
        row["stages_s"] = {k.removesuffix("_s"): round(v, 1) for k, v in meta["timings"].items()}
        row["splats"] = json.loads((out / "export" / "hierarchy.json").read_text())["num_splats"]
        row["resolution_line"] = next(
            (ln.strip() for ln in log.read_text().splitlines() if "scene.work_side" in ln), None
        )
    else:
        row["stages_s"] = _demo_timings(out / "report.md")
        m = json.loads((out / "metrics.json").read_text())
        row["completeness_view_wise"] = round(m["completeness"]["view_wise_mean"], 3)
    return row


def _markdown(title: str, cmd: str, rows: list[dict]) -> str:
    md = [
        title,
        "",
        f"`{cmd.strip()}` on {machine_line()}, {time.strftime('%Y-%m-%d %H:%M')}.",
        "Each job from an empty folder in its own process; wall seconds, the goal, per-stage seconds as "
        "the job records them, peak resident memory, 1-minute load average before and after "
        "(the machine is shared: a load above 2 means other work ran at the same time).",
        "",
        "| job | wall s | goal s | stages (s) | peak RSS MB (main process) | load before / after |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        stages = ", ".join(f"{k} {v}" for k, v in r["stages_s"].items())
        md.append(
            f"| {r['job']} | {r['wall_s']} | {r['goal_s']} | {stages} | {r['peak_rss_mb']} | "
            f"{r['load_before'][0]} / {r['load_after'][0]} |"
        )
    md.append("")
    for r in rows:
        extra = (
            f"{r['splats']} splats"
            if "splats" in r
            else f"3D Completeness (view-wise mean) {r['completeness_view_wise']}"
        )
        if r.get("resolution_line"):
            extra += f"; it logged: `{r['resolution_line']}`"
        md.append(f"- {r['job']}: `{r['command']}`; {extra}.")
    return "\n".join(md)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--jobs", nargs="+", default=["tumbler", "demo", "quick"], choices=list(GOALS))
    ap.add_argument("--root", type=Path, default=Path("/tmp/h2g_bench_pipeline"))
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config override")
    ap.add_argument("--no-write", action="store_true")
    args = ap.parse_args()
    args.root.mkdir(parents=True, exist_ok=True)
    rows = []
    for job in args.jobs:
        print(f"[{job}] running", file=sys.stderr, flush=True)
        rows.append(run_job(job, args.root, args.set))
        print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
    print(json.dumps({"rows": rows}, indent=1))
    if not args.no_write:
        cmd = "python -m tools.bench_pipeline " + shlex.join(sys.argv[1:])
        phone = [r for r in rows if r["job"] == "phone"]
        others = [r for r in rows if r["job"] != "phone"]
        if others:
            title = "## End to end: `run` on the tumbler scene, `demo`, `demo --quick`"
            update_section("pipeline", _markdown(title, cmd, others))
        if phone:
            title = "## End to end: 56 photos of 1920x1440 (the tumbler's, scaled up 2.4x)"
            update_section("pipeline_phone", _markdown(title, cmd, phone))
    return 0


if __name__ == "__main__":
    sys.exit(main())
