"""Quality of the exported hierarchy on a small synthetic scene (issue 17), by the quality chain of
:mod:`h2g_points.eval.chain`: what each step keeps of the 2D supervision, with oracle proposals.

The thresholds sit a little under the values measured when the test was written (in the comments),
so that a change that loses groups fails here."""

from __future__ import annotations

import numpy as np
import pytest

from h2g_points.config import load_config

pytestmark = pytest.mark.slow

SMALL = [
    "num_threads=1",
    "seed=0",
    "scene.densify_to=0",
    "supervision.proposals=oracle",
    "supervision.workers=1",
    "supervision.preview=false",
    "colour.iterations=400",
    "colour.image_scale=1.0",
    "colour.densify_from=100",
    "colour.densify_until=300",
    "colour.densify_every=50",
    "colour.checkpoint_every=0",
    "grouping.iterations=800",
    "grouping.warmup=100",
    "grouping.rays_per_iter=2048",
    "grouping.checkpoint_every=0",
]


@pytest.fixture(scope="module")
def chain(tmp_path_factory):
    from h2g_points.eval.chain import quality_chain
    from h2g_points.export.pipeline import export_work
    from h2g_points.scene.synth import make_synthetic_scene
    from h2g_points.supervision import supervise_scene
    from h2g_points.train.pipeline import train

    root = tmp_path_factory.mktemp("quality")
    scene, work, out = root / "scene", root / "work", root / "out"
    make_synthetic_scene(scene, preset="tabletop", seed=0, views=16, size=(160, 120))
    cfg = load_config(overrides=SMALL)
    supervise_scene(scene, work, cfg)
    train(scene, work, cfg, stage="all")
    export_work(work, out, cfg)
    return quality_chain(scene, work, out, cfg)


def _mean(chain: dict, step: str) -> float:
    return float(np.mean([v for v in chain["means"][step].values() if v is not None]))


def test_chain_keeps_the_supervision(chain):
    steps = ("2d_tree", "ray_ball", "splat_ball", "tree_node", "level_any", "level_same")
    m = {s: _mean(chain, s) for s in steps}
    # measured 2026-12-25 (this scene, seed 0, one thread; the leaf floor loss.min_norm = 2): 2d_tree
    # 0.659, ray_ball 0.859, splat_ball 0.875, tree_node 0.821, level_any 0.794, level_same 0.741,
    # table_ball 0.448 (without the floor: 0.659, 0.830, 0.821, 0.792, 0.751, 0.710, 0.286)
    assert m["2d_tree"] > 0.62, m
    assert m["ray_ball"] > 0.82, m
    assert m["splat_ball"] > 0.83, m  # the lifted features
    assert m["tree_node"] > 0.78, m
    assert m["level_any"] > 0.75, m
    assert m["level_same"] > 0.70, m
    # the trained per-splat vectors alone keep far less: the reason for lifting
    assert m["splat_ball"] > 1.7 * _mean(chain, "table_ball"), m


def test_named_levels_count_like_the_scene(chain):
    # measured: 6, 11, 22 groups against the ground truth's 5, 8, 17 (8, 11, 19 without the floor)
    gt = list(chain["gt_groups"].values())
    got = chain["exported_groups"]
    for k, (g, e) in enumerate(zip(gt, got)):
        assert g / 1.5 <= e <= 2.5 * g, (k, gt, got)


def test_unsupervised_splats_are_few_and_marked(chain):
    from pathlib import Path

    from h2g_points.export.ply import read_points_ply

    cov = chain["coverage"]  # measured: 2366 of 10640 splats never a contributor of a supervised ray
    assert cov["no_weight"] < 0.3 * cov["splats"], cov
    v = read_points_ply(Path(chain["out"]) / "export" / "points_levels.ply")
    prop = v["propagated"] == 1
    assert prop.any() and (v["supervised_weight"][prop] < 1.0).all()  # export.min_weight
    assert (v["supervised_weight"][~prop & (v["level_0"] >= 0)] >= 1.0).all()
    assert (v["level_0"][prop] >= 0).mean() > 0.9  # propagated, not left at -1
