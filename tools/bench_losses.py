"""Time one evaluation of the hierarchy loss (forward, and forward + backward) at the paper's batch
size: B = 8192 rays, D = 256, ~50 leaves in a few trees, float32, on the CPU.

    python -m tools.bench_losses                 # prints JSON, updates the "losses" section of BENCHMARKS.md
    python -m tools.bench_losses --threads 1 2 --repeats 30 --no-write

Each figure is the median of ``--repeats`` timed calls after warm-up calls (teammates share the
machine, so single timings are noisy); the per-term rows time the loss (forward +
backward) with the objective restricted to one term at a time, to show where the time goes.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shlex
import statistics
import sys
import time

import torch

from h2g_points.config.train import LossConfig
from h2g_points.geometry import lorentz
from h2g_points.train.losses import Forest, hierarchy_loss
from tools.benchmarks_md import machine_line, update_section


def random_forest(n_leaves: int, n_roots: int, gen: torch.Generator) -> list[int]:
    """Leaves split into ``n_roots`` groups, each split recursively in two (like spectral bisection)."""
    par = [-1] * n_leaves
    perm = torch.randperm(n_leaves, generator=gen).tolist()
    groups = [perm[i::n_roots] for i in range(n_roots)]

    def build(nodes: list[int]) -> int:
        if len(nodes) == 1:
            return nodes[0]
        cut = int(torch.randint(1, len(nodes), (1,), generator=gen))
        kids = [build(nodes[:cut]), build(nodes[cut:])]
        n = len(par)
        par.append(-1)
        for k in kids:
            par[k] = n
        return n

    for g in groups:
        build(g)
    return par


def timed(fn, repeats: int, warmup: int = 3) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times)


def bench(B: int, D: int, n_leaves: int, n_roots: int, threads: int, repeats: int, c: float) -> dict:
    torch.set_num_threads(threads)
    gen = torch.Generator().manual_seed(0)
    forest = Forest.from_parents(torch.tensor(random_forest(n_leaves, n_roots, gen)), n_leaves)
    # leaves of uneven size (as in an image): Dirichlet-like weights
    w = torch.rand(n_leaves, generator=gen) ** 3 + 0.01
    labels = torch.multinomial(w / w.sum(), B, replacement=True, generator=gen)
    s0 = lorentz.project(0.3 * torch.randn(B, D, generator=gen))
    s = s0.clone().requires_grad_(True)
    cfg = LossConfig()

    def fwd():
        with torch.no_grad():
            hierarchy_loss(s0, labels, forest, cfg, c, torch.Generator().manual_seed(1))

    def fwd_bwd():
        total, _ = hierarchy_loss(s, labels, forest, cfg, c, torch.Generator().manual_seed(1))
        total.backward()
        s.grad = None

    out = {
        "threads": threads,
        "forward_ms": round(timed(fwd, repeats), 2),
        "forward_backward_ms": round(timed(fwd_bwd, repeats), 2),
    }
    _, parts = hierarchy_loss(s0, labels, forest, cfg, c, torch.Generator().manual_seed(1))
    out["observed_leaves"] = int(parts["n_leaves"])
    out["observed_roots"] = int(parts["n_roots"])
    out["triplets"] = int(parts["n_triplets"])

    # where the time goes: the fused objective with one term switched on at a time (the prototypes
    # and the shared dot-product matrix are computed in every row)
    off = dict(use_leaf=False, use_root=False, use_compact=False, use_lca=False, norm_weight=0.0)
    only = {
        "none (prototypes, forward only)": {},
        "leaf": {"use_leaf": True},
        "root": {"use_root": True},
        "compact": {"use_compact": True},
        "lca": {"use_lca": True},
        "norm": {"norm_weight": cfg.norm_weight},
    }

    def with_only(flags):
        one = dataclasses.replace(cfg, **{**off, **flags})

        def run():
            total, _ = hierarchy_loss(s, labels, forest, one, c, torch.Generator().manual_seed(1))
            total.backward()
            s.grad = None

        return run

    out["only_term_forward_backward_ms"] = {
        k: round(timed(with_only(f), repeats), 2) for k, f in only.items()
    }
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--batch", type=int, default=8192)
    ap.add_argument("--dim", type=int, default=256)
    ap.add_argument("--leaves", type=int, default=50)
    ap.add_argument("--roots", type=int, default=4)
    ap.add_argument("--curvature", type=float, default=1.0)
    ap.add_argument("--threads", type=int, nargs="+", default=[torch.get_num_threads()])
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--no-write", action="store_true", help="print only, leave BENCHMARKS.md alone")
    args = ap.parse_args()
    default_threads = torch.get_num_threads()
    load_before = os.getloadavg()[0]
    rows = [
        bench(args.batch, args.dim, args.leaves, args.roots, t, args.repeats, args.curvature)
        for t in args.threads
    ]
    torch.set_num_threads(default_threads)
    load = [round(load_before, 2), round(os.getloadavg()[0], 2)]
    result = {
        "benchmark": "losses",
        "batch": args.batch,
        "dim": args.dim,
        "leaves": args.leaves,
        "roots": args.roots,
        "dtype": "float32",
        "repeats": args.repeats,
        "machine": machine_line(),
        "load_average_1min": load,
        "results": rows,
    }
    print(json.dumps(result, indent=2))
    if not args.no_write:
        cmd = "python -m tools.bench_losses " + shlex.join(sys.argv[1:])
        lines = [
            "## Hierarchy loss (`hierarchy_loss`)",
            "",
            f"`{cmd.strip()}` on {machine_line()}.",
            f"B = {args.batch} rays, D = {args.dim}, {args.leaves} leaves in {args.roots} trees, float32, "
            f"{rows[0]['triplets']} LCA triplets; median of {args.repeats} calls after warm-up. The "
            f"machine is shared with teammates (1-min load average {load[0]} before, {load[1]} after "
            "on 2 cores), so figures are noisy and inflated; with busy cores 2 threads suffer from "
            "OpenMP contention.",
            "",
            "| threads | forward ms | forward + backward ms | one term only (fwd + bwd, ms; prototypes always) |",
            "|---|---|---|---|",
        ]
        for r in rows:
            per = ", ".join(f"{k} {v}" for k, v in r["only_term_forward_backward_ms"].items())
            lines.append(f"| {r['threads']} | {r['forward_ms']} | {r['forward_backward_ms']} | {per} |")
        update_section("losses", "\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
