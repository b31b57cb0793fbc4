"""Benchmark the splat rasteriser (issue 3): prints JSON and writes the "rasterize" section of BENCHMARKS.md.

    python -m tools.bench_rasterize            # full run (a few minutes on 2 cores)
    python -m tools.bench_rasterize --quick    # fewer repeats

Workloads:
  * standard: 256x256, about 30 contributing splats per pixel (measured and reported), C = 3, 32, 256,
    forward and forward+backward, cpp backend at 1 and 2 threads and the torch reference; the backward
    gets fixed random cotangents on values and alpha (torch.autograd.backward with grad_tensors, so no
    loss arithmetic over the [H, W, C] image is timed with it);
  * 800x600 with 1e5 splats (C = 3 and 32; cpp only: the reference would take minutes), and the
    forward-only top-k path (values [N, 1], K = 16) as the grouping stage calls it;
Times are medians of repeats (min in brackets); the machine is shared, so the load average before and
after is recorded.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

from h2g_points.render import core_available, rasterize
from tools.benchmarks_md import machine_line, update_section


def loadavg() -> list[float]:
    try:
        return [float(x) for x in Path("/proc/loadavg").read_text().split()[:3]]
    except OSError:  # pragma: no cover
        return []


def scene(n: int, width: int, height: int, channels: int, seed: int = 0, scale: float = 0.03):
    """Splats spread uniformly through the view frustum at depths 2..6 (float32)."""
    g = np.random.default_rng(seed)
    f = 0.8 * width
    K = np.array([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1]])
    z = g.uniform(2, 6, n)
    x = (g.uniform(-0.55, 0.55, n) * width / f) * z
    y = (g.uniform(-0.55, 0.55, n) * height / f) * z
    means = np.stack([x, y, z], 1)
    quats = g.normal(size=(n, 4))
    scales = scale * np.exp(0.3 * g.normal(size=(n, 3)))
    opac = g.uniform(0.05, 0.5, n)
    values = g.uniform(0, 1, (n, channels))
    tensors = [torch.tensor(a, dtype=torch.float32) for a in (means, quats, scales, opac, values)]
    return tensors, (np.eye(4), K, width, height)


CPU_MS: list[float] = []  # process CPU time per call of the last timeit (all threads)


def timeit(fn, repeats: int, warmup: int = 1) -> tuple[float, float]:
    """(median, min) wall milliseconds per call; CPU_MS[0] gets the median process CPU ms per call.

    The garbage collector is off while timing (as the standard library's timeit does): otherwise its
    full collections over the interpreter's objects (torch, numpy) land in random repeats."""
    for _ in range(warmup):
        fn()
    ts, cs = [], []
    gc.collect()
    gc.disable()
    try:
        for _ in range(repeats):
            c = time.process_time()
            t = time.perf_counter()
            fn()
            ts.append(time.perf_counter() - t)
            cs.append(time.process_time() - c)
    finally:
        gc.enable()
    CPU_MS[:] = [float(np.median(cs) * 1e3)]
    return float(np.median(ts) * 1e3), float(np.min(ts) * 1e3)


def render_fns(tensors, cam, backend: str):
    leaves = [t.clone().requires_grad_(True) for t in tensors]
    h, w = cam[3], cam[2]
    g = torch.Generator().manual_seed(0)
    cv = torch.randn(h, w, tensors[4].shape[1], generator=g)
    ca = torch.randn(h, w, generator=g)

    def fwd():
        return rasterize(*leaves, *cam, backend=backend)

    def fwd_bwd():  # random cotangents on values and alpha, passed straight to the backward
        out = rasterize(*leaves, *cam, backend=backend)
        torch.autograd.backward([out.values, out.alpha], [cv, ca])
        for t in leaves:
            t.grad = None

    return fwd, fwd_bwd


def contributors(tensors, cam) -> float:
    with torch.no_grad():
        out = rasterize(*tensors, *cam, top_k=512)
    return float((out.ids >= 0).sum(-1).float().mean())


def with_threads(n: int, fn):
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        return fn()
    finally:
        torch.set_num_threads(before)


def bench_standard(args) -> list[dict]:
    rows = []
    for channels in (3, 32, 256):
        tensors, cam = scene(args.n_standard, 256, 256, channels)
        contrib = contributors(tensors, cam)
        for backend, threads in (("cpp", 1), ("cpp", 2), ("torch", 2)):
            reps = args.repeats if backend == "cpp" else args.torch_repeats
            # one warm-up call also for the reference: its first call pays for growing the allocator
            fwd, fwd_bwd = render_fns(tensors, cam, backend)
            f_med, f_min = with_threads(threads, lambda fwd=fwd, reps=reps: timeit(fwd, reps, 1))
            f_cpu = CPU_MS[0]
            fb_med, fb_min = with_threads(threads, lambda fb=fwd_bwd, reps=reps: timeit(fb, reps, 1))
            fb_cpu = CPU_MS[0]
            row = dict(
                workload="256x256",
                n=args.n_standard,
                channels=channels,
                contributors_per_pixel=round(contrib, 1),
                backend=backend,
                threads=threads,
                fwd_ms=round(f_med, 2),
                fwd_min_ms=round(f_min, 2),
                fwd_bwd_ms=round(fb_med, 2),
                fwd_bwd_min_ms=round(fb_min, 2),
                fwd_cpu_ms=round(f_cpu, 2),
                fwd_bwd_cpu_ms=round(fb_cpu, 2),
            )
            rows.append(row)
            print(json.dumps(row), file=sys.stderr)
    return rows


def bench_large(args) -> list[dict]:
    rows = []
    for channels in (3, 32):
        tensors, cam = scene(100_000, 800, 600, channels, seed=1, scale=0.01)
        contrib = contributors(tensors, cam)
        for backend, threads in (("cpp", 1), ("cpp", 2)):  # the reference would take minutes here
            reps = args.repeats
            fwd, fwd_bwd = render_fns(tensors, cam, backend)
            f_med, f_min = with_threads(threads, lambda fwd=fwd, reps=reps: timeit(fwd, reps))
            fb_med, fb_min = with_threads(threads, lambda fb=fwd_bwd, reps=reps: timeit(fb, reps))
            row = dict(
                workload="800x600",
                n=100_000,
                channels=channels,
                contributors_per_pixel=round(contrib, 1),
                backend=backend,
                threads=threads,
                fwd_ms=round(f_med, 2),
                fwd_min_ms=round(f_min, 2),
                fwd_bwd_ms=round(fb_med, 2),
                fwd_bwd_min_ms=round(fb_min, 2),
            )
            rows.append(row)
            print(json.dumps(row), file=sys.stderr)
    # the grouping stage's forward-only top-k path
    tensors, cam = scene(100_000, 800, 600, 1, seed=1, scale=0.01)

    def topk():
        with torch.no_grad():
            return rasterize(*tensors, *cam, top_k=16)

    med, mn = with_threads(2, lambda: timeit(topk, args.repeats))
    row = dict(workload="800x600 top_k=16 (no grad)", n=100_000, channels=1, backend="cpp", threads=2)
    row.update(fwd_ms=round(med, 2), fwd_min_ms=round(mn, 2))
    rows.append(row)
    print(json.dumps(row), file=sys.stderr)
    return rows


def markdown(result: dict) -> str:
    std = result["standard"]
    lines = [
        "## rasterize",
        "",
        f"Command: `{result['command']}`  ",
        f"Machine: {result['machine']}  ",
        f"When: {result['when']}; load average before {result['load_before']}, after {result['load_after']} "
        "(the 2 cores are shared with other work: figures are medians of repeats, min in brackets).",
        "",
        f"Standard workload: 256x256, N = {std[0]['n']} splats, float32, about "
        f"{std[0]['contributors_per_pixel']} contributing splats per pixel; wall ms per call, median (min); "
        "CPU ms = process CPU time per call (all threads; with 1 thread it is the work itself, undisturbed "
        "by the other processes' load).",
        "",
        "| C | backend | threads | forward ms | forward+backward ms | CPU ms per call (fwd / fwd+bwd) |",
        "|---|---|---|---|---|---|",
    ]
    for r in std:
        lines.append(
            f"| {r['channels']} | {r['backend']} | {r['threads']} | {r['fwd_ms']} ({r['fwd_min_ms']}) "
            f"| {r['fwd_bwd_ms']} ({r['fwd_bwd_min_ms']}) | {r['fwd_cpu_ms']} / {r['fwd_bwd_cpu_ms']} |"
        )
    lines += [
        "",
        "Goal at C = 32 (issue 3, 2 threads): forward <= 5 ms, forward+backward <= 15 ms, >= 50x the reference.",
        "Speed-up of cpp (the faster of 1 and 2 threads) over the torch reference:",
        "",
    ]
    for c in (3, 32, 256):
        cpp = [r for r in std if r["channels"] == c and r["backend"] == "cpp"]
        ref = next(r for r in std if r["channels"] == c and r["backend"] == "torch")
        f = min(r["fwd_ms"] for r in cpp)
        fb = min(r["fwd_bwd_ms"] for r in cpp)
        lines.append(
            f"- C = {c}: forward {ref['fwd_ms'] / f:.0f}x, forward+backward {ref['fwd_bwd_ms'] / fb:.0f}x"
        )
    lines += [
        "",
        "800x600, N = 1e5 splats (float32):",
        "",
        "| workload | C | contributors/px | backend | threads | forward ms | forward+backward ms |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in result["large"]:
        fb = f"{r['fwd_bwd_ms']} ({r['fwd_bwd_min_ms']})" if "fwd_bwd_ms" in r else "-"
        lines.append(
            f"| {r['workload']} | {r['channels']} | {r.get('contributors_per_pixel', '-')} | {r['backend']} "
            f"| {r['threads']} | {r['fwd_ms']} ({r['fwd_min_ms']}) | {fb} |"
        )
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=15, help="repeats of each cpp measurement (median)")
    p.add_argument("--torch-repeats", type=int, default=2, help="repeats of each torch-reference measurement")
    p.add_argument("--n-standard", type=int, default=22_000, help="splats in the 256x256 workload")
    p.add_argument("--quick", action="store_true", help="5 repeats (1 for the torch reference)")
    p.add_argument("--no-write", action="store_true", help="print JSON only, leave BENCHMARKS.md alone")
    args = p.parse_args(argv)
    if args.quick:
        args.repeats, args.torch_repeats = 5, 1
    if not core_available():
        raise SystemExit("the rasteriser core is not built: pip install --no-build-isolation -e .")
    os.environ.setdefault("H2G_PROGRESS", "0")
    result = dict(
        command="python -m tools.bench_rasterize " + " ".join(argv if argv is not None else sys.argv[1:]),
        machine=machine_line(),
        when=time.strftime("%Y-%m-%d %H:%M"),
        load_before=loadavg(),
    )
    result["standard"] = bench_standard(args)
    result["large"] = bench_large(args)
    result["load_after"] = loadavg()
    print(json.dumps(result, indent=2))
    if not args.no_write:
        update_section("rasterize", markdown(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
