"""Export: recursive HDBSCAN tree, nested levels, PLY files, hierarchy.json, the CLI verb."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from h2g_points.config import Config, load_config
from h2g_points.errors import InputError
from h2g_points.export.config import EPS_SCHEDULE, ExportConfig, level_names_for
from h2g_points.export.hierarchy import _fit_tree, _select, build_hierarchy
from h2g_points.export.pipeline import export_work
from h2g_points.export.ply import read_points_ply, write_points_ply
from h2g_points.export.synthetic import planted_features, planted_work
from h2g_points.layout import OutDir


def ari(a: np.ndarray, b: np.ndarray) -> float:
    from sklearn.metrics import adjusted_rand_score

    return float(adjusted_rand_score(a, b))


@pytest.fixture(scope="module")
def planted(tmp_path_factory):
    root = tmp_path_factory.mktemp("planted")
    gt = planted_work(root / "work", n=3000, dim=16, scene_dir=root / "scene", seed=0)
    # planted features carry no supervision pairs: levels by the rule 'eps', which reads scale
    # levels from the split heights; persistence drops the chance splits of the planted blobs
    result = export_work(root / "work", root / "out", load_config(None, ["export.min_persistence=1.5"]))
    return root, gt, result


def assert_nested(labels: np.ndarray) -> None:
    """Every group of level k+1 lies inside one group of level k."""
    for k in range(labels.shape[1] - 1):
        fine, coarse = labels[:, k + 1], labels[:, k]
        ok = fine >= 0
        pairs = np.unique(np.stack([fine[ok], coarse[ok]], axis=1), axis=0)
        assert len(np.unique(pairs[:, 0])) == len(pairs), f"a level-{k + 1} group spans two level-{k} groups"
        assert ((fine < 0) == (coarse < 0)).all()


# ----------------------------------------------------------------------------------------------
# the HDBSCAN building block


@pytest.mark.parametrize("single", [True, False])
def test_reselected_tree_equals_fresh_hdbscan(single):
    import hdbscan

    gt = planted_features(1500, 8, seed=3)
    x = gt.tangent.astype(np.float64)
    cfg = ExportConfig(allow_single_cluster=single)
    condensed, stability = _fit_tree(x, cfg)
    for eps in (3.0, 0.5, 0.3, 0.1, 0.02):
        ref = hdbscan.HDBSCAN(
            min_cluster_size=30, min_samples=30, cluster_selection_epsilon=eps, allow_single_cluster=single
        ).fit(x)
        np.testing.assert_array_equal(_select(condensed, stability, eps, cfg), ref.labels_)


def test_eps_schedule_is_the_papers():
    # appendix B.2: 0.05 steps 0.50..0.20, 0.025 steps to 0.10, 0.01 steps to 0.04, 0.005 to 0.02, then to 0.002
    s = np.array(EPS_SCHEDULE)
    assert s[0] == 0.5 and s[-1] == 0.002 and (np.diff(s) < 0).all()
    np.testing.assert_allclose(np.diff(s[:7]), -0.05)
    np.testing.assert_allclose(np.diff(s[6:11]), -0.025)
    np.testing.assert_allclose(np.diff(s[10:17]), -0.01)
    np.testing.assert_allclose(np.diff(s[16:21]), -0.005)
    cfg = ExportConfig()
    assert cfg.sweep[-len(s) :] == list(s) and cfg.sweep[0] > 0.5


# ----------------------------------------------------------------------------------------------
# the tree and its levels


def test_planted_hierarchy_is_recovered_and_nested(planted):
    _, gt, result = planted
    labels = result.labels
    clean = gt.labels[:, 0] >= 0
    for k in range(3):
        assert ari(gt.labels[clean, k], labels[clean, k]) > 0.97, f"level {k}"
    assert [len(np.unique(labels[clean, k])) for k in range(3)] == [3, 9, 18]
    assert (labels >= 0).all()  # noise splats joined the nearest cluster
    assert_nested(labels)


@pytest.mark.parametrize("rule", ["eps", "depth"])
def test_levels_nested_on_unstructured_features(rule):
    # irregular multi-scale structure: blobs of random widths at random places, some overlapping
    rng = np.random.default_rng(1)
    centres = rng.uniform(0, 2.0, (30, 5))
    x = np.concatenate([c + rng.standard_normal((80, 5)) * rng.uniform(0.01, 0.15) for c in centres])
    tree = build_hierarchy(x, ExportConfig(levels=4), show_progress=False)
    assert tree.num_nodes > 10 and tree.max_depth >= 3
    labels = tree.level_labels(4, rule)
    assert_nested(labels)
    # the label at level k is an ancestor (or the node itself) of the label at level k + 1
    table = tree.ancestor_table()
    for k in range(3):
        np.testing.assert_array_equal(table[labels[:, k + 1], tree.depth[labels[:, k]]], labels[:, k])
    # finest level: the deepest node of every splat
    np.testing.assert_array_equal(labels[:, -1], tree.leaf) if rule == "eps" else None


def test_eps_rule_keeps_sequential_sibling_splits_in_one_level():
    # sibling groups at unequal distances split at neighbouring epsilons, one after the other (a
    # medium group splits off at 0.4, its two siblings at 0.35): by depth the second split would push
    # groups one level down
    gt = planted_features(4000, 16, seed=2)
    tree = build_hierarchy(gt.tangent, ExportConfig(), show_progress=False)
    clean = gt.labels[:, 0] >= 0
    by_eps, by_depth = tree.level_labels(3, "eps"), tree.level_labels(3, "depth")
    assert [ari(gt.labels[clean, k], by_eps[clean, k]) for k in range(3)] == [1.0, 1.0, 1.0]
    assert min(ari(gt.labels[clean, k], by_depth[clean, k]) for k in range(3)) < 0.95  # the depth rule here
    bands = tree.level_bands(3)
    assert bands[0][0] >= bands[0][1] > bands[1][0] >= bands[1][1] > bands[2][0] >= bands[2][1]
    explicit = tree.level_labels(3, "eps", [bands[0][1], bands[1][1], bands[2][1]])
    np.testing.assert_array_equal(explicit, by_eps)


def test_scale_runs():
    from h2g_points.export.hierarchy import scale_runs

    runs = scale_runs(np.array([0.75, 0.4, 0.35, 0.125, 0.1, 0.09, 0.08, 0.07, 0.06]), 3)
    assert [r.tolist() for r in runs] == [[0.75], [0.4, 0.35], [0.125, 0.1, 0.09, 0.08, 0.07, 0.06]]
    assert [r.tolist() for r in scale_runs(np.array([0.3, 0.1]), 3)] == [[0.3], [0.1]]
    assert [r.tolist() for r in scale_runs(np.array([0.3, 0.1]), 1)] == [[0.3, 0.1]]


def test_leaf_selection_keeps_splitting_noisy_groups():
    # noisier planted groups (RMS noise 0.06 against fine groups 0.11 apart, 10 % noise splats): 'eom'
    # keeps medium groups whole at every epsilon (their whole is more stable), 'leaf' splits them
    gt = planted_features(3000, 16, seed=0, noise=0.06, noise_fraction=0.1)
    clean = gt.labels[:, 0] >= 0
    scores = {}
    for method in ("leaf", "eom"):
        tree = build_hierarchy(gt.tangent, ExportConfig(cluster_selection_method=method), show_progress=False)
        labels = tree.level_labels(3)
        scores[method] = [ari(gt.labels[clean, k], labels[clean, k]) for k in range(3)]
    assert min(scores["leaf"][:2]) > 0.97 and scores["leaf"][2] > 0.8, scores  # 1.0, 1.0, 0.84 when written
    assert scores["eom"][1] < 0.9 and scores["eom"][2] < scores["leaf"][2] - 0.1, scores  # 0.52, 0.64


def test_subsampled_nodes_still_recover_groups():
    gt = planted_features(4000, 16, seed=2)
    cfg = ExportConfig(max_cluster_points=600)
    tree = build_hierarchy(gt.tangent, cfg, show_progress=False)
    labels = tree.level_labels(3)
    clean = gt.labels[:, 0] >= 0
    assert (labels >= 0).all()
    assert ari(gt.labels[clean, 2], labels[clean, 2]) > 0.95
    assert_nested(labels)
    again = build_hierarchy(gt.tangent, cfg, show_progress=False).level_labels(3)
    np.testing.assert_array_equal(labels, again)  # seeded subsets: deterministic


def test_pca_and_full_dimension_agree():
    gt = planted_features(2000, 48, seed=4)
    a = build_hierarchy(gt.tangent, ExportConfig(pca_dim=8), show_progress=False).level_labels(3)
    b = build_hierarchy(gt.tangent, ExportConfig(pca_dim=0), show_progress=False).level_labels(3)
    # PCA to 8 dimensions recovers the planted levels exactly; the full 48 dimensions nearly (their
    # noise dimensions blur a few borders: 0.970 / 0.977 / 0.977 on an AMD EPYC, the BLAS and its
    # roundings differ between machines)
    for k in range(3):
        assert ari(a[:, k], gt.labels[:, k]) > 0.99
        assert ari(b[:, k], gt.labels[:, k]) > 0.96
        assert ari(a[:, k], b[:, k]) > 0.96


def test_node_cap_and_invalid_rows():
    gt = planted_features(2000, 8, seed=5)
    x = gt.tangent.copy()
    x[7, 3] = np.nan
    tree = build_hierarchy(x, ExportConfig(max_nodes=6), show_progress=False)
    assert tree.num_nodes <= 6 and tree.capped
    labels = tree.level_labels(3)
    assert (labels[7] == -1).all() and (np.delete(labels, 7, axis=0) >= 0).all()
    assert_nested(labels)


def test_whole_cloud_without_structure_is_one_group():
    x = np.random.default_rng(0).standard_normal((400, 4)) * 1e-3
    tree = build_hierarchy(x, ExportConfig(), show_progress=False)
    labels = tree.level_labels(3)
    assert tree.num_nodes == 1 and (labels == 0).all()


def test_bad_feature_arrays():
    with pytest.raises(InputError, match="non-empty"):
        build_hierarchy(np.zeros((0, 4)), show_progress=False)
    with pytest.raises(InputError, match="floating"):
        build_hierarchy(np.zeros((10, 4), np.int64), show_progress=False)


def test_config_validation_and_level_names():
    with pytest.raises(InputError, match="non-increasing"):
        load_config(overrides=["export.eps_schedule=[0.1, 0.2]"])
    with pytest.raises(InputError, match="max_nodes"):
        load_config(overrides=["export.max_nodes=70000"])
    with pytest.raises(InputError, match="cluster_selection_method"):
        load_config(overrides=["export.cluster_selection_method=dbscan"])
    assert level_names_for(3) == ["coarse", "medium", "fine"]
    assert level_names_for(2) == ["coarse", "fine"]
    assert level_names_for(5) == ["coarse", "medium_1", "medium_2", "medium_3", "fine"]
    assert ExportConfig(levels=2, level_names=["a", "b"]).names == ["a", "b"]


# ----------------------------------------------------------------------------------------------
# files


def test_export_files_and_hierarchy_json(planted):
    root, _, result = planted
    o = OutDir(root / "out")
    for p in (o.points_levels, o.level_ply(0), o.level_ply(1), o.level_ply(2), o.hierarchy_json, o.features):
        assert p.exists(), p
    assert not o.level_ply(3).exists()
    assert not list(o.export_dir.glob(".*tmp*"))
    scene, work = o.read_binding()
    assert scene == (root / "scene").resolve() and work == (root / "work").resolve()
    doc = json.loads(o.hierarchy_json.read_text())
    assert doc["levels"] == ["coarse", "medium", "fine"]
    nodes = {n["id"]: n for n in doc["nodes"]}
    assert len(nodes) == doc["num_nodes"] == result.tree.num_nodes
    assert nodes[0]["parent"] is None and nodes[0]["size"] == 3000
    for n in doc["nodes"]:
        for c in n["children"]:
            assert nodes[c]["parent"] == n["id"] and nodes[c]["depth"] == n["depth"] + 1
            assert nodes[c]["eps"] <= (n["eps"] if n["eps"] is not None else np.inf)
        if n["children"]:
            assert sum(nodes[c]["size"] for c in n["children"]) == n["size"]
    counts = np.array([n["counts"] for n in doc["nodes"]])
    assert (counts.sum(axis=0) == 3000).all()
    for n in doc["nodes"]:
        if n["level"] is not None:
            assert n["counts"][n["level"]] == n["size"]


def test_ply_round_trip_plyfile_and_open3d(planted):
    root, _, result = planted
    o = OutDir(root / "out")
    from plyfile import PlyData

    ply = PlyData.read(str(o.points_levels))
    assert ply.byte_order == "<" and not ply.text
    v = ply["vertex"].data
    types = {name: v.dtype[name].str for name in v.dtype.names}
    assert types["x"] == "<f4" and types["red"] == "|u1" and types["level_0"] == "<i4"
    assert list(v.dtype.names)[:9] == ["x", "y", "z", "red", "green", "blue", "level_0", "level_1", "level_2"]
    with np.load(o.features) as f:
        labels, xyz = f["labels"], f["xyz"]
    idx = v["splat_index"]
    np.testing.assert_array_equal(np.stack([v[f"level_{k}"] for k in range(3)], axis=1), labels[idx])
    np.testing.assert_array_equal(np.stack([v["x"], v["y"], v["z"]], axis=1), xyz[idx])
    lev = read_points_ply(o.level_ply(1))
    np.testing.assert_array_equal(lev["level_1"], labels[idx, 1])
    # one colour per group at level 1, different groups different colours
    rgb = np.stack([lev["red"], lev["green"], lev["blue"]], axis=1)
    pairs = np.unique(np.concatenate([lev["level_1"][:, None], rgb], axis=1), axis=0)
    assert len(pairs) == len(np.unique(lev["level_1"])) == len(np.unique(pairs[:, 1:], axis=0))

    o3d = pytest.importorskip("open3d")
    pc = o3d.io.read_point_cloud(str(o.points_levels))
    pts = np.asarray(pc.points)
    assert pts.shape == (len(v), 3)
    np.testing.assert_allclose(pts, np.stack([v["x"], v["y"], v["z"]], axis=1), atol=1e-6)
    cols = np.asarray(pc.colors)
    np.testing.assert_allclose(cols * 255, np.stack([v["red"], v["green"], v["blue"]], axis=1), atol=0.5)


def test_write_points_ply_validates(tmp_path):
    xyz = np.zeros((4, 3), np.float32)
    rgb = np.zeros((4, 3), np.uint8)
    p = tmp_path / "a.ply"
    with pytest.raises(InputError, match="float32"):
        write_points_ply(p, xyz.astype(np.float64), rgb)
    with pytest.raises(InputError, match="must be one of"):
        write_points_ply(p, xyz, rgb, {"level_0": np.zeros(4, np.int64)})
    with pytest.raises(InputError, match=r"shape \[4\]"):
        write_points_ply(p, xyz, rgb, {"level_0": np.zeros(3, np.int32)})
    with pytest.raises(InputError, match="not a valid"):
        write_points_ply(p, xyz, rgb, {"red": np.zeros(4, np.int32)})
    bad = xyz.copy()
    bad[1, 2] = np.inf
    with pytest.raises(InputError, match="non-finite"):
        write_points_ply(p, bad, rgb)
    assert not p.exists()
    write_points_ply(p, xyz, rgb, {"q": np.arange(4, dtype=np.uint16)})
    assert read_points_ply(p)["q"].dtype == np.dtype("<u2")


def test_failed_write_leaves_no_file(tmp_path, monkeypatch):
    import plyfile

    def boom(self, stream):
        stream.write(b"ply\nformat binary_little_endian 1.0\n")  # half a file, then a crash
        raise RuntimeError("disk full")

    p = tmp_path / "b.ply"
    write_points_ply(p, np.zeros((2, 3), np.float32), np.zeros((2, 3), np.uint8))
    before = p.read_bytes()
    monkeypatch.setattr(plyfile.PlyData, "write", boom)
    with pytest.raises(RuntimeError):
        write_points_ply(p, np.ones((3, 3), np.float32), np.zeros((3, 3), np.uint8))
    assert p.read_bytes() == before
    assert sorted(x.name for x in tmp_path.iterdir()) == ["b.ply"]


def test_non_finite_splat_is_dropped_alone(tmp_path):
    from h2g_points.export.synthetic import write_work
    from h2g_points.layout import WorkDir

    gt = planted_features(1200, 8, seed=6)
    means, tangent = gt.means.copy(), gt.tangent.copy()
    means[5, 1] = np.nan  # no position: dropped from the PLY files
    tangent[9, 0] = np.inf  # no feature: kept, unassigned
    write_work(tmp_path / "w", means, tangent)
    WorkDir(tmp_path / "w").bind_scene(tmp_path / "scene")
    res = export_work(tmp_path / "w", tmp_path / "o", Config())
    v = read_points_ply(OutDir(tmp_path / "o").points_levels)
    assert len(v["x"]) == 1199 and 5 not in v["splat_index"]
    row = np.flatnonzero(v["splat_index"] == 9)[0]
    assert all(v[f"level_{k}"][row] == -1 for k in range(3))
    assert (np.delete(res.labels, [5, 9], axis=0) >= 0).all()
    assert np.isfinite(np.stack([v["x"], v["y"], v["z"]])).all()


def test_bad_work_folders(tmp_path):
    from h2g_points.utils.io import atomic_savez

    with pytest.raises(InputError, match="scene.json"):
        export_work(tmp_path / "nothing", tmp_path / "o")
    planted_work(tmp_path / "w", n=200, dim=4, scene_dir=tmp_path / "s")
    atomic_savez(tmp_path / "w" / "grouping" / "features.npz", tangent=np.zeros((199, 4), np.float32))
    with pytest.raises(InputError, match="199 rows, expected one per splat"):
        export_work(tmp_path / "w", tmp_path / "o")
    atomic_savez(tmp_path / "w" / "grouping" / "features.npz", u=np.zeros((200, 4), np.float32))
    with pytest.raises(InputError, match="'tangent'"):
        export_work(tmp_path / "w", tmp_path / "o")


def test_cli_export(tmp_path):
    planted_work(tmp_path / "w", n=900, dim=8, scene_dir=tmp_path / "s", seed=1)
    run = [sys.executable, "-m", "h2g_points", "export", str(tmp_path / "w"), "--out", str(tmp_path / "o")]
    r = subprocess.run([*run, "--levels", "2"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    doc = json.loads(OutDir(tmp_path / "o").hierarchy_json.read_text())
    assert doc["levels"] == ["coarse", "fine"]
    assert "level_1" in read_points_ply(OutDir(tmp_path / "o").points_levels)
    assert not OutDir(tmp_path / "o").level_ply(2).exists()
    r = subprocess.run([*run, "--levels", "0"], capture_output=True, text=True)
    assert r.returncode == 2 and "Traceback" not in r.stderr and r.stderr.strip().count("\n") == 0
    r = subprocess.run(
        [sys.executable, "-m", "h2g_points", "export", str(tmp_path / "nope"), "--out", str(tmp_path / "o")],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 2 and "not a work folder" in r.stderr and "Traceback" not in r.stderr
