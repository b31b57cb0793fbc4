"""Speed and memory of both training stages at the default settings, on the tumbler scene and on a
synthetic scene: stage 2 (grouping) iterations per second, stage 1 (colour) wall time, and the peak
resident memory of each stage (``resource.getrusage``, each stage measured in its own process).

    python -m tools.bench_train                       # both scenes, both stages; writes the "train" section
    python -m tools.bench_train --scenes synthetic --stages grouping --threads 1 2 --no-write
    python -m tools.bench_train --reuse-colour        # keep fitted splats from an earlier run

Work folders live under ``--root`` (default /tmp/h2g_bench_train): the synthetic scene is made there
with ``h2g-points synth`` and both scenes are supervised there (builtin proposals) when their
supervision is missing. Stage 2 is timed over ``--steps`` iterations after ``--warmup`` (not the
full 20k of the default config: the figure of interest is the time per iteration, from which the
table projects 20k); each row is the median over the timed steps, with the 10th and 90th percentiles,
because teammates share the machine. The load average at the start is recorded with every row.
Stage 1 runs the full default colour stage (3000 iterations), once per scene.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import statistics
import subprocess
import sys
import time
from pathlib import Path

from tools.benchmarks_md import machine_line, update_section

REPO = Path(__file__).resolve().parent.parent
TUMBLER = REPO.parent / "shared" / "data" / "tumbler"


def _load() -> float:
    try:
        return float(os.getloadavg()[0])
    except OSError:  # pragma: no cover
        return float("nan")


def _peak_rss_mb() -> float:
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def worker(args) -> dict:
    """One stage of one scene in this process; returns its JSON record."""
    import torch

    torch.set_num_threads(args.threads)
    os.environ.setdefault("H2G_PROGRESS", "0")
    from h2g_points.config import load_config
    from h2g_points.layout import WorkDir

    cfg = load_config(None, [f"num_threads={args.threads}", *args.set])
    work = WorkDir(args.work)
    rec: dict = {"scene": args.scene_name, "stage": args.worker, "threads": args.threads, "load": _load()}
    if args.worker == "colour":
        from h2g_points.train.pipeline import train

        t0 = time.perf_counter()
        rep = train(args.scene, args.work, cfg, stage="colour")["colour"]
        rec.update(
            seconds=time.perf_counter() - t0,
            iterations=rep["iterations"],
            splats=rep["splats"],
            test_psnr=rep.get("test_psnr"),
        )
    else:
        from h2g_points.scene import load_scene
        from h2g_points.splats import Splats
        from h2g_points.train import core_available
        from h2g_points.train.grouping import GroupingTrainer, build_ray_pools

        scene = load_scene(args.scene, cfg.scene)
        splats = Splats.load(work.splats_file)
        trainer = GroupingTrainer(scene, work, splats, cfg)
        t0 = time.perf_counter()
        trainer.pools = build_ray_pools(scene, work, splats, cfg, torch.Generator().manual_seed(cfg.seed + 2))
        pools_s = time.perf_counter() - t0
        for _ in range(args.warmup):
            trainer.step()
        times = []
        for _ in range(args.steps):
            t = time.perf_counter()
            trainer.step()
            times.append(time.perf_counter() - t)
        times.sort()
        med = statistics.median(times)
        g = cfg.grouping
        rec.update(
            splats=len(splats),
            views=len(trainer.pools),
            pool_rays=int(sum(p.labels.numel() for p in trainer.pools)),
            pools_s=pools_s,
            steps=args.steps,
            ms_per_step=1000 * med,
            ms_p10=1000 * times[len(times) // 10],
            ms_p90=1000 * times[(len(times) * 9) // 10],
            iterations_per_s=1.0 / med,
            projected_s=g.iterations * med + pools_s,
            iterations=g.iterations,
            settings=f"D={g.feature_dim}, splat_dim={g.splat_dim or g.feature_dim}, head={g.head}, "
            f"B={g.rays_per_iter}, K={g.top_k}, variant={g.variant}",
            compiled_kernels=core_available(),
        )
    rec["peak_rss_mb"] = _peak_rss_mb()
    return rec


def _run(cmd: list[str], env=None) -> None:
    print("+", " ".join(cmd), file=sys.stderr, flush=True)
    subprocess.run(cmd, check=True, env=env)


def prepare(root: Path, scenes: list[str]) -> dict[str, tuple[Path, Path]]:
    """Scene and work folder of each scene, supervised (and the synthetic scene made) if needed."""
    exe = [sys.executable, "-m", "h2g_points"]
    out = {}
    for name in scenes:
        if name == "tumbler":
            scene = TUMBLER
            if not (scene / "sparse" / "0").exists():
                print(f"skipping tumbler: {scene} not found", file=sys.stderr)
                continue
        else:
            scene = root / "synthetic" / "scene"
            if not (scene / "sparse" / "0").exists():
                _run([*exe, "synth", str(scene), "--seed", "0"])
        work = root / name / "work"
        sup = work / "supervision"
        if not sup.exists() or not any(sup.glob("*.npz")):
            _run([*exe, "supervise", str(scene), "--work", str(work)])
        out[name] = (scene, work)
    return out


def run_stage(stage: str, name: str, scene: Path, work: Path, threads: int, args) -> dict:
    cmd = [
        sys.executable,
        __file__,
        "--worker",
        stage,
        "--scene",
        str(scene),
        "--scene-name",
        name,
        "--work",
        str(work),
        "--threads",
        str(threads),
        "--steps",
        str(args.steps),
        "--warmup",
        str(args.warmup),
    ]
    for s in args.set:
        cmd += ["--set", s]
    env = dict(os.environ, OMP_NUM_THREADS=str(threads), H2G_PROGRESS="0")
    print("+", " ".join(cmd[1:]), file=sys.stderr, flush=True)
    res = subprocess.run(cmd, check=True, env=env, stdout=subprocess.PIPE, text=True)
    return json.loads(res.stdout.strip().splitlines()[-1])


def markdown(records: list[dict], command: str) -> str:
    lines = [
        "## Training (stage 1 colour, stage 2 grouping)",
        "",
        f"`{command}` on {machine_line()}; {time.strftime('%Y-%m-%d %H:%M')}. Default config; each stage",
        "in its own process (peak RSS = `getrusage` max resident set of that process). Stage 2: median",
        "time per iteration over the timed steps after warm-up (p10-p90 in brackets; the machine is",
        "shared, the load average at the start is given), projected to the config's 20k iterations",
        "plus the one-off top-K rendering of every view's ray pool.",
        "",
    ]
    g = [r for r in records if r["stage"] == "grouping"]
    if g:
        lines += [
            "| scene | threads | splats | views | ms / iteration | it/s | 20k its (projected) | ray pools | peak RSS | load |",
            "|---|---|---|---|---|---|---|---|---|---|",
        ]
        for r in g:
            lines.append(
                f"| {r['scene']} | {r['threads']} | {r['splats']} | {r['views']} | {r['ms_per_step']:.1f} "
                f"({r['ms_p10']:.1f}-{r['ms_p90']:.1f}) | {r['iterations_per_s']:.1f} | "
                f"{r['projected_s'] / 60:.1f} min | {r['pools_s']:.1f} s | {r['peak_rss_mb']:.0f} MB | {r['load']:.1f} |"
            )
        lines += [
            "",
            f"Stage 2 settings: {g[0]['settings']}; compiled kernels: {g[0]['compiled_kernels']}.",
            "",
        ]
    c = [r for r in records if r["stage"] == "colour"]
    if c:
        lines += [
            "| scene | threads | colour iterations | seconds | splats | held-out PSNR | peak RSS | load |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for r in c:
            psnr = f"{r['test_psnr']:.2f}" if r.get("test_psnr") is not None else "-"
            lines.append(
                f"| {r['scene']} | {r['threads']} | {r['iterations']} | {r['seconds']:.0f} | {r['splats']} | "
                f"{psnr} | {r['peak_rss_mb']:.0f} MB | {r['load']:.1f} |"
            )
    return "\n".join(lines) + "\n"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenes", nargs="+", default=["tumbler", "synthetic"], choices=["tumbler", "synthetic"])
    ap.add_argument("--stages", nargs="+", default=["colour", "grouping"], choices=["colour", "grouping"])
    ap.add_argument("--threads", nargs="+", type=int, default=[1, 2])
    ap.add_argument("--steps", type=int, default=200, help="timed stage-2 iterations per row")
    ap.add_argument("--warmup", type=int, default=20)
    ap.add_argument("--root", default="/tmp/h2g_bench_train")
    ap.add_argument("--reuse-colour", action="store_true", help="skip stage 1 where splats exist")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config override")
    ap.add_argument("--no-write", action="store_true")
    # internal: one stage in this process
    ap.add_argument("--worker", choices=["colour", "grouping"], help=argparse.SUPPRESS)
    ap.add_argument("--scene", help=argparse.SUPPRESS)
    ap.add_argument("--scene-name", help=argparse.SUPPRESS)
    ap.add_argument("--work", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        args.threads = args.threads[0]
        print(json.dumps(worker(args)))
        return 0
    command = "python -m tools.bench_train " + shlex.join(sys.argv[1:])
    records = []
    for name, (scene, work) in prepare(Path(args.root), args.scenes).items():
        splats = work / "colour" / "splats.npz"
        if "colour" in args.stages and not (args.reuse_colour and splats.exists()):
            records.append(run_stage("colour", name, scene, work, args.threads[0], args))
        if "grouping" in args.stages:
            if not splats.exists():
                records.append(run_stage("colour", name, scene, work, args.threads[0], args))
            for t in args.threads:
                records.append(run_stage("grouping", name, scene, work, t, args))
    print(json.dumps({"machine": machine_line(), "command": command, "records": records}, indent=1))
    if not args.no_write and records:
        update_section("train", markdown(records, command))
    return 0


if __name__ == "__main__":
    sys.exit(main())
