"""Seconds per image of the 2D supervision for each source, and its quality on a synthetic scene.

    python -m tools.bench_supervision [--tumbler ../shared/data/tumbler] [--images 12] [--no-write]

1. Tumbler photos (800x600): per-image seconds in this process (median over ``--images`` images,
   each stage separately) for builtin proposals + builtin descriptors, and for SAM / DINO with
   *tiny randomly initialised* models (SAM at its real 1024 input size, DINO at 448): those two
   only measure the plumbing (pre-processing, prompting, filtering, pooling), never a real
   network's cost or quality. Then the whole ``supervise_scene`` over all photos with 2 workers.
2. A synthetic tabletop scene (``h2g-points synth``, 8 views 320x240) with ground truth: the
   ``builtin`` and ``oracle`` sources, each with both tree modes. Quality:
   - proposal recall: mean best IoU of the ground-truth object and part masks (>= 0.5% of the image)
     against the proposals;
   - leaf purity: pixel fraction of each leaf in its majority ground-truth part;
   - triplet accuracy: over random leaf triplets (a, b, c) whose ground truth says a and b share a
     deeper level than a and c (group < object < part), the fraction where the forest agrees (LCA of
     a, b strictly deeper than that of a, c; leaves in different trees meet above every root);
     ties count half.

The machine is shared with other processes: times are medians, and still noisy.
Prints JSON; writes the "supervision" section of BENCHMARKS.md.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from h2g_points.config.supervision import SupervisionConfig
from h2g_points.supervision.pipeline import supervise_image
from h2g_points.supervision.proposals import image_proposals
from tools.benchmarks_md import machine_line, update_section

REPO = Path(__file__).resolve().parent.parent


def tiny_models(folder: Path) -> tuple[Path, Path]:
    import torch
    from transformers import (
        Dinov2Config,
        Dinov2Model,
        SamConfig,
        SamMaskDecoderConfig,
        SamModel,
        SamPromptEncoderConfig,
        SamVisionConfig,
    )

    torch.manual_seed(0)
    vc = SamVisionConfig(
        hidden_size=32,
        num_hidden_layers=2,
        num_attention_heads=2,
        output_channels=32,
        global_attn_indexes=[1],
        window_size=8,
        mlp_dim=64,
        num_pos_feats=16,
    )
    pc = SamPromptEncoderConfig(hidden_size=32, mask_input_channels=4)
    mc = SamMaskDecoderConfig(
        hidden_size=32, num_hidden_layers=2, num_attention_heads=2, mlp_dim=64, iou_head_hidden_dim=32
    )
    sam = folder / "sam"
    SamModel(
        SamConfig(
            vision_config=vc.to_dict(), prompt_encoder_config=pc.to_dict(), mask_decoder_config=mc.to_dict()
        )
    ).save_pretrained(sam)
    dino = folder / "dino"
    Dinov2Model(
        Dinov2Config(
            hidden_size=64, num_hidden_layers=2, num_attention_heads=2, intermediate_size=128, patch_size=14
        )
    ).save_pretrained(dino)
    return sam, dino


def time_images(images: list[np.ndarray], cfg: SupervisionConfig) -> dict:
    supervise_image(images[0], cfg)  # warm-up (model loading, imports)
    total, stages, leaves = [], {}, []
    for img in images:
        t = time.perf_counter()
        sup = supervise_image(img, cfg)
        total.append(time.perf_counter() - t)
        for k, v in sup.stats["seconds"].items():
            stages.setdefault(k, []).append(v)
        leaves.append(sup.n_leaves)
    return {
        "seconds": float(np.median(total)),
        "stages": {k: float(np.median(v)) for k, v in stages.items()},
        "leaves": float(np.mean(leaves)),
        "images": len(images),
    }


# ----------------------------------------------------------------------------------------------
# quality on a synthetic scene


def lca_depth_matrix(parents: np.ndarray, L: int) -> np.ndarray:
    """[L, L] depth of the LCA of every leaf pair (-1 across trees)."""
    chains = []
    for a in range(L):
        c, v = [], a
        while v >= 0:
            c.append(v)
            v = parents[v]
        chains.append(c[::-1])  # root first
    D = np.full((L, L), -1, np.int64)
    for a in range(L):
        for b in range(a, L):
            ca, cb = chains[a], chains[b]
            k = 0
            while k < min(len(ca), len(cb)) and ca[k] == cb[k]:
                k += 1
            D[a, b] = D[b, a] = k - 1
    return D


def quality(sup, gt_levels: list[np.ndarray], proposals_masks: np.ndarray, rng) -> dict:
    lab = sup.leaf_labels
    L = sup.n_leaves
    # majority ground-truth node of every leaf at every level
    maj = np.zeros((L, len(gt_levels)), np.int64)
    purity_num = 0
    for k, g in enumerate(gt_levels):
        ok = lab >= 0
        pairs = lab[ok].astype(np.int64) * (int(g.max()) + 1) + g[ok]
        cnt = np.bincount(pairs, minlength=L * (int(g.max()) + 1)).reshape(L, -1)
        maj[:, k] = cnt.argmax(1)
        if k == len(gt_levels) - 1:
            purity_num = cnt.max(1).sum() / max(ok.sum(), 1)
    # ground-truth shared depth of pairs: number of leading levels with equal nodes
    eq = maj[:, None, :] == maj[None, :, :]
    shared = np.cumprod(eq, axis=2).sum(axis=2)
    D = lca_depth_matrix(sup.parents.astype(np.int64), L)
    good, n = 0.0, 0
    for _ in range(20000):
        a, b, c = rng.integers(0, L, 3)
        if len({a, b, c}) < 3 or shared[a, b] <= shared[a, c]:
            continue
        n += 1
        good += 1.0 if D[a, b] > D[a, c] else (0.5 if D[a, b] == D[a, c] else 0.0)
    # proposal recall over object and part masks
    ious = []
    flat = proposals_masks.reshape(proposals_masks.shape[0], -1)
    for g in gt_levels[1:]:
        for node in np.unique(g):
            m = (g == node).ravel()
            if node == 0 or m.mean() < 0.005:
                continue
            if flat.shape[0] == 0:
                ious.append(0.0)
                continue
            inter = flat[:, m].sum(1)
            union = flat.sum(1) + m.sum() - inter
            ious.append(float((inter / union).max()))
    return {
        "triplet_acc": good / max(n, 1),
        "triplets": n,
        "leaf_purity": float(purity_num),
        "recall_iou": float(np.mean(ious)) if ious else 0.0,
        "leaves": L,
        "trees": int(len(set(sup.roots.tolist()))),
    }


def synthetic_quality(tmp: Path, views: int) -> tuple[list[dict], dict]:
    from h2g_points.scene import load_scene
    from h2g_points.scene.synth import make_synthetic_scene

    scene_dir = tmp / "synth"
    make_synthetic_scene(scene_dir, preset="tabletop", seed=0, views=views, size=(320, 240))
    scene = load_scene(scene_dir)
    n_levels = len(json.loads((scene_dir / "gt" / "hierarchy.json").read_text())["levels"])
    rows, times = [], {}
    rng = np.random.default_rng(0)
    for source in ("builtin", "oracle"):
        for mode in ("spectral", "containment"):
            cfg = SupervisionConfig(proposals=source, tree_mode=mode)
            acc = []
            ts = []
            for v in scene.views:
                gt = [
                    cv2.imread(
                        str(scene_dir / "gt" / "masks" / v.stem / f"level_{k}.png"), cv2.IMREAD_UNCHANGED
                    ).astype(np.int64)
                    for k in range(n_levels)
                ]
                t = time.perf_counter()
                sup = supervise_image(v.image, cfg, stem=v.stem, scene_dir=scene_dir)
                ts.append(time.perf_counter() - t)
                props = image_proposals(v.image, cfg, stem=v.stem, scene_dir=scene_dir).masks()
                acc.append(quality(sup, gt, props, rng))
            row = {"proposals": source, "tree_mode": mode}
            for k in acc[0]:
                row[k] = float(np.mean([a[k] for a in acc]))
            rows.append(row)
            times[source] = float(np.median(ts))
            print(json.dumps(row), file=sys.stderr)
    return rows, times


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--tumbler", default=str(REPO.parent / "shared" / "data" / "tumbler"))
    ap.add_argument("--images", type=int, default=12)
    ap.add_argument("--synth-views", type=int, default=8)
    ap.add_argument("--no-write", action="store_true")
    args = ap.parse_args()
    tumbler = Path(args.tumbler)
    names = sorted(p.name for p in (tumbler / "images").iterdir())[: args.images]
    images = [cv2.imread(str(tumbler / "images" / n))[:, :, ::-1].copy() for n in names]
    out: dict = {"benchmark": "supervision", "machine": machine_line(), "tumbler_images": len(images)}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        sources = {"builtin": SupervisionConfig()}
        try:
            sam, dino = tiny_models(tmp)
            sources["sam (tiny random model)"] = SupervisionConfig(proposals="sam", sam_checkpoint=str(sam))
            sources["dino descriptors (tiny random model)"] = SupervisionConfig(
                descriptors="dino", dino_checkpoint=str(dino)
            )
        except ImportError:
            print("transformers missing: SAM/DINO rows skipped", file=sys.stderr)
        out["per_image"] = {}
        for name, cfg in sources.items():
            out["per_image"][name] = time_images(images if "sam" not in name else images[:4], cfg)
            print(name, json.dumps(out["per_image"][name]), file=sys.stderr)
        # the whole scene through supervise_scene with 2 workers (image loading included)
        from h2g_points.config import load_config
        from h2g_points.supervision.pipeline import supervise_scene

        cfg = load_config(overrides=["supervision.workers=2"])
        t = time.perf_counter()
        paths = supervise_scene(tumbler, tmp / "work", cfg)
        wall = time.perf_counter() - t
        t = time.perf_counter()
        supervise_scene(tumbler, tmp / "work", cfg)
        cached = time.perf_counter() - t
        out["scene"] = {
            "images": len(paths),
            "seconds": wall,
            "seconds_per_image": wall / len(paths),
            "cached_rerun_seconds": cached,
        }
        print(json.dumps(out["scene"]), file=sys.stderr)
        rows, synth_times = synthetic_quality(tmp, args.synth_views)
        out["synthetic"] = rows
        out["synthetic_seconds_per_image"] = synth_times
    out["load_average"] = os.getloadavg()[1]
    print(json.dumps(out, indent=2))
    if args.no_write:
        return 0
    L = [
        "## 2D hierarchy supervision",
        "",
        f"`python -m tools.bench_supervision --images {args.images} --synth-views {args.synth_views}` on {machine_line()}; "
        f"load average {out['load_average']:.1f} on {os.cpu_count()} cores during the run (other jobs).",
        "",
        f"Per image on the tumbler photos (800x600, the first {len(images)} by name; SAM: 4), in one process, "
        "median seconds (the machine is shared with teammates' jobs: noisy). SAM and DINO rows use tiny "
        "*randomly initialised* models: they measure only the plumbing (pre- and post-processing, 32x32 "
        "point prompts, filtering, pooling), not a real ViT-H / ViT-B (whose CPU cost is far larger) and not "
        "quality; with random weights the IoU/stability filters drop most masks, so SAM's mask post-processing "
        "is under-counted too.",
        "",
        "| source | s / image | proposals | leaves | descriptors | trees | mean leaves |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, r in out["per_image"].items():
        s = r["stages"]
        L.append(
            f"| {name} | {r['seconds']:.3f} | {s['proposals']:.3f} | {s['leaves']:.3f} | {s['descriptors']:.3f} | "
            f"{s['trees']:.3f} | {r['leaves']:.1f} |"
        )
    sc = out["scene"]
    L += [
        "",
        f"`supervise_scene` over all {sc['images']} tumbler photos, builtin, 2 workers (spawned processes; "
        f"image loading and undistortion, previews included): {sc['seconds']:.1f} s = "
        f"{sc['seconds_per_image']:.2f} s / image wall; rerun with unchanged settings (all cached): "
        f"{sc['cached_rerun_seconds']:.2f} s.",
        "",
        f"Quality on a synthetic tabletop scene ({args.synth_views} views 320x240, seed 0), builtin descriptors; "
        "higher is better for all three measures (see the tool's docstring):",
        "",
        "| proposals | tree mode | triplet accuracy | leaf purity | proposal recall (IoU) | leaves | trees |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in out["synthetic"]:
        L.append(
            f"| {r['proposals']} | {r['tree_mode']} | {r['triplet_acc']:.3f} | {r['leaf_purity']:.3f} | "
            f"{r['recall_iou']:.3f} | {r['leaves']:.1f} | {r['trees']:.1f} |"
        )
    st = out["synthetic_seconds_per_image"]
    L += [
        "",
        "Synthetic seconds per image (320x240): " + ", ".join(f"{k} {v:.3f}" for k, v in st.items()) + ".",
    ]
    update_section("supervision", "\n".join(L))
    return 0


if __name__ == "__main__":
    sys.exit(main())
