"""Time and peak memory of every stage against the number of splats and of views (issue 18: 10^6
splats and 300 views within 16 GiB at the defaults).

    python -m tools.bench_scale                                   # 1e4, 1e5, 1e6 splats x 30, 300 views
    python -m tools.bench_scale --splats 10000 100000 --views 30 --no-write
    python -m tools.bench_scale --splats 3000 --views 6 --size 160x120 --colour 20 --grouping 40 --no-write

For each view count a synthetic tabletop scene (``--size``, default 320x240) is made once and supervised
once (the supervision does not depend on the splats; its folder is copied into every run); for each
splat count the sparse points are densified to that many initial splats (``scene.densify_to``), then
the colour stage, the grouping stage, the export and the per-view renders run, each in its own process
(wall seconds; peak resident memory of that process from ``os.wait4``). The training stages run
``--colour`` and ``--grouping`` iterations instead of the defaults' 3000 and 20000 (everything else at
the defaults), so their one-off parts (initialisation, ray pools, lifted features) are measured in
full and their loops per iteration: the table gives both and the loops projected to the defaults.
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


def _default_iterations() -> dict[str, int]:
    """The default preset's iteration counts, which the projections in brackets assume."""
    from h2g_points.config import load_config

    cfg = load_config()
    return {"colour": int(cfg.colour.iterations), "grouping": int(cfg.grouping.iterations)}


DEFAULT_ITERATIONS = _default_iterations()
MEMORY_GOAL_GB = 16.0
LOAD = os.getloadavg()  # at the start


def _cli() -> list[str]:
    return [sys.executable, "-m", "h2g_points"]


def run_stage(name: str, cmd: list[str], log: Path) -> dict:
    env = dict(os.environ, H2G_PROGRESS="0")
    t0 = time.perf_counter()
    with open(log, "a") as fh:
        fh.write(f"$ {' '.join(cmd)}\n")
        fh.flush()
        proc = subprocess.Popen(cmd, env=env, stdout=fh, stderr=subprocess.STDOUT)
        _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    code = os.waitstatus_to_exitcode(status)
    if code != 0:
        raise SystemExit(f"{name}: exit {code}; see {log}\n{log.read_text()[-3000:]}")
    return {"stage": name, "wall_s": round(wall, 2), "peak_rss_mb": round(usage.ru_maxrss / 1024, 1)}


def _scene(
    root: Path, views: int, size: tuple[int, int], log: Path, sets: list[str]
) -> tuple[Path, Path, dict]:
    """The synthetic scene of ``views`` views and its supervision (made once, reused)."""
    scene = root / f"scene_v{views}"
    sup_work = root / f"supervision_v{views}"
    made = {}
    if not (scene / "gt" / "synth.json").exists():
        if scene.exists():
            shutil.rmtree(scene)
        w, h = size
        made["synth"] = run_stage(
            "synth", [*_cli(), "synth", str(scene), "--views", str(views), "--size", f"{w}x{h}"], log
        )
    if not (sup_work / "supervision").is_dir():
        flags = [a for s in sets for a in ("--set", s)]
        made["supervise"] = run_stage(
            "supervise", [*_cli(), "supervise", str(scene), "--work", str(sup_work), *flags], log
        )
    return scene, sup_work, made


def run_case(root: Path, scene: Path, sup_work: Path, views: int, splats: int, args) -> dict:
    name = f"v{views}_n{splats}"
    work, out, log = root / name / "work", root / name / "out", root / f"{name}.log"
    if (root / name).exists():
        shutil.rmtree(root / name)
    work.mkdir(parents=True)
    shutil.copytree(sup_work / "supervision", work / "supervision")
    sets = [
        f"scene.densify_to={splats}",
        f"colour.iterations={args.colour}",
        f"grouping.iterations={args.grouping}",
    ]
    sets += args.set
    flags = [a for s in sets for a in ("--set", s)]
    rows = [
        run_stage(
            "colour", [*_cli(), "train", str(scene), "--work", str(work), "--stage", "colour", *flags], log
        ),
        run_stage(
            "grouping",
            [*_cli(), "train", str(scene), "--work", str(work), "--stage", "grouping", *flags],
            log,
        ),
        run_stage("export", [*_cli(), "export", str(work), "--out", str(out), *flags], log),
        run_stage("render_levels", [*_cli(), "render-levels", str(out), *flags], log),
    ]
    meta = json.loads((work / "meta.json").read_text())
    colour, grouping = meta.get("colour", {}), meta.get("grouping", {})
    by = {r["stage"]: r for r in rows}
    if colour.get("loop_seconds") and args.colour:
        loop = colour["loop_seconds"]
        by["colour"]["s_per_iteration"] = round(loop / args.colour, 4)
        by["colour"]["one_off_s"] = round(by["colour"]["wall_s"] - loop, 2)
        by["colour"]["splats_after"] = colour.get("splats")
    if grouping.get("loop_seconds") and args.grouping:
        loop = grouping["loop_seconds"]
        by["grouping"]["s_per_iteration"] = round(loop / args.grouping, 4)
        by["grouping"]["one_off_s"] = round(by["grouping"]["wall_s"] - loop, 2)
    case = {"views": views, "splats": splats, "stages": rows}
    _project([case])
    return case


def _project(cases: list[dict]) -> None:
    """Each looped stage's seconds at the default iteration counts: one-off + per-iteration x count."""
    for c in cases:
        for r in c["stages"]:
            if "s_per_iteration" in r:
                r["projected_defaults_s"] = round(
                    r["one_off_s"] + r["s_per_iteration"] * DEFAULT_ITERATIONS[r["stage"]], 1
                )


def _markdown(cases: list[dict], setup: dict, run: dict, args) -> str:
    md = [
        "## Scale: time and memory against splats and views",
        "",
        f"`{run['command']}` on {run['machine']}, {run['when']}; load average (1 min) "
        f"{run['load_start']:.1f} at the start, {run['load_end']:.1f} at the end (other jobs distort the "
        "seconds, not the memory).",
        f"Synthetic tabletop at {args.size}; initial splats = `scene.densify_to`; colour {args.colour} and "
        f"grouping {args.grouping} iterations (projected to the defaults' {DEFAULT_ITERATIONS['colour']} and "
        f"{DEFAULT_ITERATIONS['grouping']} in brackets); "
        "every stage in its own process: wall seconds / peak resident MB of that process. Goal: peak "
        f"memory <= {MEMORY_GOAL_GB:g} GiB at the defaults.",
        "",
        "| views | splats | supervise (once) | colour | grouping | export | render levels | peak GB |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for c in cases:
        by = {r["stage"]: r for r in c["stages"]}
        sup = setup.get(c["views"], {}).get("supervise")
        cells = [f"{sup['wall_s']} s / {sup['peak_rss_mb']:.0f}" if sup else "-"]
        for s in ("colour", "grouping", "export", "render_levels"):
            r = by[s]
            extra = f" ({r['projected_defaults_s']} s)" if "projected_defaults_s" in r else ""
            cells.append(f"{r['wall_s']} s{extra} / {r['peak_rss_mb']:.0f}")
        peak = max(r["peak_rss_mb"] for r in c["stages"]) / 1024
        md.append(f"| {c['views']} | {c['splats']} | " + " | ".join(cells) + f" | {peak:.2f} |")
    return "\n".join(md)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--root", type=Path, default=Path("/tmp/h2g_bench_scale"))
    ap.add_argument("--splats", type=int, nargs="+", default=[10_000, 100_000, 1_000_000])
    ap.add_argument("--views", type=int, nargs="+", default=[30, 300])
    ap.add_argument("--size", default="320x240")
    ap.add_argument("--colour", type=int, default=200, help="colour iterations")
    ap.add_argument("--grouping", type=int, default=500, help="grouping iterations")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config override")
    ap.add_argument("--no-write", action="store_true")
    ap.add_argument(
        "--from-json",
        type=Path,
        metavar="JSON",
        help="no runs: the table of an earlier invocation's printed JSON, its projections recomputed "
        "for today's default iteration counts (with --write, into BENCHMARKS.md)",
    )
    args = ap.parse_args()
    if args.from_json is not None:
        doc = json.loads(args.from_json.read_text())
        run = doc["run"]
        args.size, args.colour, args.grouping = run["size"], run["colour"], run["grouping"]
        cases = doc["cases"]
        _project(cases)
        run = dict(
            run,
            command=run["command"]
            + f" (projections: python -m tools.bench_scale --from-json {args.from_json})",
        )
        md = _markdown(cases, {int(k): v for k, v in doc["setup"].items()}, run, args)
        print(md)
        if not args.no_write:
            update_section("scale", md)
        return 0
    args.root.mkdir(parents=True, exist_ok=True)
    size = tuple(int(x) for x in args.size.split("x"))
    cases, setup = [], {}
    for views in args.views:
        log = args.root / f"scene_v{views}.log"
        scene, sup_work, made = _scene(args.root, views, size, log, args.set)
        setup[views] = made
        if made:
            print(json.dumps({"views": views, **made}), file=sys.stderr, flush=True)
        for n in args.splats:
            print(f"[{views} views, {n} splats] running", file=sys.stderr, flush=True)
            cases.append(run_case(args.root, scene, sup_work, views, n, args))
            print(json.dumps(cases[-1]), file=sys.stderr, flush=True)
    run = {
        "command": ("python -m tools.bench_scale " + shlex.join(sys.argv[1:])).strip(),
        "machine": machine_line(),
        "when": time.strftime("%Y-%m-%d %H:%M"),
        "load_start": LOAD[0],
        "load_end": os.getloadavg()[0],
        "size": args.size,
        "colour": args.colour,
        "grouping": args.grouping,
    }
    print(json.dumps({"run": run, "setup": setup, "cases": cases}, indent=1))
    if not args.no_write:
        update_section("scale", _markdown(cases, setup, run, args))
    return 0


if __name__ == "__main__":
    sys.exit(main())
