"""2D hierarchy supervision: proposals, leaves, descriptors, forests, the per-scene cache and the CLI."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from h2g_points.errors import InputError
from h2g_points.supervision.config import SupervisionConfig
from h2g_points.supervision.descriptors import builtin_descriptors, pool_feature_map
from h2g_points.supervision.leaves import ProposalSet, build_leaves, containment_parents
from h2g_points.supervision.pipeline import (
    ImageSupervision,
    build_forest,
    load_supervision,
    preview_image,
    supervise_image,
)
from h2g_points.supervision.proposals import (
    builtin_proposals,
    check_folder_names,
    read_folder_masks,
    rle_decode,
    rle_encode,
)


def nested_masks(H=60, W=80):
    m = np.zeros((5, H, W), bool)
    m[0] = True  # everything
    m[1, 10:50, 10:40] = True  # A
    m[2, 20:30, 15:25] = True  # A1 inside A
    m[3, 10:50, 45:75] = True  # B
    m[4, 8:52, 43:77] = True  # B', slightly larger than B: B's parent
    return m


def test_nested_masks_give_the_expected_leaves():
    m = nested_masks()
    leaves = build_leaves(ProposalSet.from_masks(m), containment=0.8, closing_kernel=0, min_leaf_area=10)
    assert leaves.mask_parents.tolist() == [-1, 0, 1, 4, 0]
    # leaves: the smallest covering mask of every pixel
    expect = np.where(m[2], 2, np.where(m[1], 1, np.where(m[3], 3, np.where(m[4], 4, 0))))
    got = leaves.leaf_mask[leaves.labels]
    np.testing.assert_array_equal(got, expect)
    assert (leaves.labels >= 0).all()
    assert sorted(leaves.leaf_mask.tolist()) == [0, 1, 2, 3, 4]
    # every leaf has one ancestor path to the root proposal
    assert leaves.mask_roots().tolist() == [0, 0, 0, 0, 0]


def test_containment_threshold_decides_the_parent():
    areas = np.array([100, 200, 400])
    inter = np.array([[100, 85, 50], [85, 200, 200], [50, 200, 400]], float)
    assert containment_parents(areas, inter, 0.8).tolist() == [1, 2, -1]
    assert containment_parents(areas, inter, 0.9).tolist() == [-1, 2, -1]


def test_proposal_cells_round_trip_and_drop_uncovered_pixels():
    rng = np.random.default_rng(0)
    m = rng.random((70, 20, 30)) < 0.1  # > 64 masks: several 64-bit words per pixel
    m[:, :2] = False
    P = ProposalSet.from_masks(m)
    np.testing.assert_array_equal(P.masks(), m)
    assert (P.cells[:2] == -1).all() and P.cell_areas().sum() == (m.any(0)).sum()


def test_closing_fills_gaps_and_small_components_are_dropped():
    m = np.zeros((2, 40, 40), bool)
    m[0, 5:35, 5:35] = True
    m[0, 5:35, 19:21] = False  # a 2-pixel crack through the square
    m[1, 37:39, 37:39] = True  # a 4-pixel speck
    leaves = build_leaves(ProposalSet.from_masks(m), closing_kernel=5, min_leaf_area=10)
    assert leaves.n_leaves == 1 and leaves.leaf_mask.tolist() == [0]
    assert (leaves.labels[8:32, 5:35] == 0).all()  # crack closed (away from the ends)
    assert (leaves.labels[37:39, 37:39] == -1).all()
    open_ = build_leaves(ProposalSet.from_masks(m), closing_kernel=0, min_leaf_area=1)
    assert (open_.labels[5:35, 19:21] == -1).all() and open_.n_leaves == 2


# ----------------------------------------------------------------------------------------------
# folder formats


def test_rle_matches_pycocotools():
    mask_utils = pytest.importorskip("pycocotools.mask")
    rng = np.random.default_rng(1)
    for shape in [(7, 5), (30, 41)]:
        m = cv2.dilate((rng.random(shape) < 0.05).astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
        m[0, 0] = True
        ref = mask_utils.encode(np.asfortranarray(m.astype(np.uint8)))
        ours = rle_encode(m)
        assert ours["counts"] == ref["counts"].decode() and ours["size"] == list(ref["size"])
        np.testing.assert_array_equal(rle_decode({"size": ref["size"], "counts": ref["counts"]}), m)


def test_folder_reads_sam_json_npz_and_png_stacks(tmp_path):
    m = nested_masks(30, 40)
    # SAM's records: compressed RLE, uncompressed RLE (a count list), and a boolean array
    recs = [{"segmentation": rle_encode(m[0]), "area": int(m[0].sum())}]
    flat = m[1].T.ravel()
    runs = np.diff(np.concatenate([[0], np.flatnonzero(np.diff(flat.astype(int))) + 1, [flat.size]]))
    recs.append({"segmentation": {"size": [30, 40], "counts": runs.tolist()}})  # starts with zeros
    recs += [{"segmentation": x.tolist()} for x in m[2:]]
    (tmp_path / "a.json").write_text(json.dumps(recs))
    np.savez(tmp_path / "b.npz", masks=m)
    (tmp_path / "c").mkdir()
    for i, x in enumerate(m):
        cv2.imwrite(str(tmp_path / "c" / f"{i}.png"), x.astype(np.uint8) * 255)
    (tmp_path / "c" / "metadata.csv").write_text("id,area\n")
    for stem in "abc":
        np.testing.assert_array_equal(read_folder_masks(tmp_path, stem, (30, 40)), m)
    check_folder_names(tmp_path, ["a", "b", "c"], "supervision.proposals_path")
    with pytest.raises(InputError, match=r"b\.npz: masks are 40x30 \(WxH\), expected the image's 80x60"):
        read_folder_masks(tmp_path, "b", (60, 80))
    # masks at the photo's size for a view resized smaller (scene.max_side, scene.work_side): nearest
    half = read_folder_masks(tmp_path, "b", (15, 20))
    np.testing.assert_array_equal(
        half, [cv2.resize(x.astype(np.uint8), (20, 15), interpolation=cv2.INTER_NEAREST) > 0 for x in m]
    )
    with pytest.raises(InputError, match=r"b\.npz: masks are 40x30 \(WxH\), expected the image's 20x20"):
        read_folder_masks(tmp_path, "b", (20, 20))
    with pytest.raises(InputError, match=r"a\.json: record 0 is 40x30"):
        read_folder_masks(tmp_path, "a", (60, 80))
    with pytest.raises(InputError, match="name no image of the scene"):
        check_folder_names(tmp_path, ["a", "b"], "supervision.proposals_path")
    with pytest.raises(InputError, match=r"no masks for 1 of 4 images \(d\)"):
        check_folder_names(tmp_path, ["a", "b", "c", "d"], "supervision.proposals_path")
    (tmp_path / "e.json").write_text("{not json")
    with pytest.raises(InputError, match=r"e\.json: not valid JSON"):
        read_folder_masks(tmp_path, "e", (30, 40))


# ----------------------------------------------------------------------------------------------
# builtin proposals and descriptors on a drawn tabletop


def tabletop(H=240, W=320, seed=0):
    """A drawn scene: wall, table, a two-part mug, a box; and its regions (name -> mask)."""
    rng = np.random.default_rng(seed)
    img = np.zeros((H, W, 3), np.float32)
    img[:] = (200, 205, 215)  # wall
    regions = {}
    table = np.zeros((H, W), bool)
    table[140:, :] = True
    img[table] = (140, 90, 50)
    body = np.zeros((H, W), bool)
    body[70:150, 60:120] = True
    lid = np.zeros((H, W), bool)
    lid[55:70, 55:125] = True
    box = np.zeros((H, W), bool)
    cv2.circle(box.view(np.uint8), (230, 130), 35, 1, -1)
    img[body] = (40, 120, 200)
    img[lid] = (220, 60, 50)
    img[box.astype(bool)] = (60, 170, 70)
    img += rng.normal(0, 4, img.shape)
    img = cv2.GaussianBlur(img, (0, 0), 0.8)
    regions = {"table": table & ~body & ~box, "body": body, "lid": lid, "mug": body | lid, "ball": box}
    return np.clip(img, 0, 255).astype(np.uint8), regions


def iou(a, b):
    return (a & b).sum() / max((a | b).sum(), 1)


def test_builtin_proposals_are_nested_overlapping_and_find_the_objects():
    img, regions = tabletop()
    cfg = SupervisionConfig()
    P = builtin_proposals(img, cfg)
    masks = P.masks()
    assert masks.shape[1:] == img.shape[:2] and 5 <= masks.shape[0] <= 200
    for name in ("table", "body", "lid", "ball"):
        best = max(iou(m, regions[name]) for m in masks)
        assert best > 0.85, (name, best)
    areas = masks.reshape(len(masks), -1).sum(1)
    inter = masks.reshape(len(masks), -1).astype(np.float32) @ masks.reshape(len(masks), -1).T.astype(
        np.float32
    )
    contained = inter / areas[:, None]
    nested = (contained > 0.99) & (areas[None, :] > areas[:, None])
    overlap = (inter > 0) & (contained < 0.8) & (contained.T < 0.8)
    assert nested.any() and overlap.any()


def test_builtin_descriptors_are_unit_vectors_and_separate_colours():
    img, regions = tabletop()
    labels = np.full(img.shape[:2], -1, np.int32)
    for i, name in enumerate(["table", "body", "lid", "ball"]):
        labels[regions[name]] = i
    labels[regions["body"] & (np.arange(320)[None, :] >= 90)] = 4  # body's right half: a 5th leaf
    z = builtin_descriptors(img, labels, 5)
    np.testing.assert_allclose(np.linalg.norm(z, axis=1), 1.0, rtol=1e-5)
    W = z @ z.T
    assert W[1, 4] > W[1, 2] and W[1, 4] > W[1, 0]  # the two halves of the body are alike


def test_pooled_feature_maps_weight_patches_by_coverage():
    feat = np.zeros((2, 2, 2), np.float32)
    feat[0, 0] = (1, 0)
    feat[0, 1] = (0, 1)
    labels = np.full((4, 4), -1, np.int32)
    labels[0:2, 0:2] = 0  # the whole of patch (0, 0)
    labels[0:2, 1:3] = 1  # half of patch (0, 0), half of (0, 1)
    z = pool_feature_map(feat, labels, 2)
    np.testing.assert_allclose(z[0], [1, 0], atol=1e-6)
    np.testing.assert_allclose(z[1], [np.sqrt(0.5), np.sqrt(0.5)], atol=1e-6)


def check_forest(sup: ImageSupervision):
    L = sup.n_leaves
    assert sup.parents.shape == sup.depths.shape and sup.roots.shape == (L,)
    assert sup.leaf_labels.min() >= -1 and sup.leaf_labels.max() == L - 1
    for a in range(L):
        chain = sup.ancestors(a)
        assert chain[-1] == sup.roots[a] and sup.depths[a] == len(chain) - 1
    internal = np.arange(L, sup.n_nodes)
    has_child = np.isin(internal, sup.parents)
    assert has_child.all()  # every internal node has children (no dangling nodes)
    for v in internal:
        assert (sup.parents == v).sum() >= 2


@pytest.mark.parametrize("mode", ["spectral", "containment"])
def test_supervise_image_gives_a_valid_forest(mode):
    img, regions = tabletop()
    sup = supervise_image(img, SupervisionConfig(tree_mode=mode))
    check_forest(sup)
    assert sup.leaf_labels.shape == img.shape[:2] and sup.leaf_labels.dtype == np.int32
    assert (sup.leaf_labels < 0).mean() < 0.05
    # the mug's leaves do not share a tree with the wall's
    lab = sup.leaf_labels
    wall = np.zeros(img.shape[:2], bool)
    wall[:40, 150:] = True
    wall_leaf = np.bincount(lab[wall & (lab >= 0)]).argmax()
    lid_leaf = np.bincount(lab[regions["lid"] & (lab >= 0)]).argmax()
    assert (
        sup.roots[wall_leaf] != sup.roots[lid_leaf]
        or sup.ancestors(wall_leaf)[1] != sup.ancestors(lid_leaf)[1]
    )
    # processing at a smaller size still gives label maps at the image's size
    small = supervise_image(img, SupervisionConfig(tree_mode=mode, max_side=160))
    assert small.leaf_labels.shape == img.shape[:2]
    check_forest(small)
    prev = preview_image(img, sup)
    assert prev.shape == (240, 960, 3) and prev.dtype == np.uint8


def test_containment_mode_keeps_the_proposal_nesting():
    m = nested_masks()
    leaves = build_leaves(ProposalSet.from_masks(m), closing_kernel=0, min_leaf_area=10)
    z = np.eye(5, dtype=np.float32)  # descriptors that say nothing: structure from containment
    parents, _ = build_forest(leaves, z, mode="containment")
    sup = ImageSupervision(leaves.labels, parents, parents[:5], parents)
    leaf_of = {int(mk): a for a, mk in enumerate(leaves.leaf_mask)}

    # A1's leaf and A's leaf meet below the root; so do B and B'
    def lca(a, b):
        pa = []
        v = a
        while v >= 0:
            pa.append(v)
            v = parents[v]
        v = b
        while v not in pa:
            v = parents[v]
        return v

    root = lca(leaf_of[0], leaf_of[3])
    assert parents[root] == -1
    assert lca(leaf_of[1], leaf_of[2]) != root and lca(leaf_of[3], leaf_of[4]) != root
    del sup
    # in spectral mode with orthogonal descriptors there is no such structure: a star of 5 leaves
    p2, _ = build_forest(leaves, z, mode="spectral")
    assert p2.shape[0] == 6 and (p2[:5] == 5).all()


def test_nesting_mode_is_the_containment_forest_as_given():
    m = nested_masks()
    leaves = build_leaves(ProposalSet.from_masks(m), closing_kernel=0, min_leaf_area=10)
    leaf_of = {int(mk): a for a, mk in enumerate(leaves.leaf_mask)}
    g = np.random.default_rng(0)
    z = (np.ones((5, 5)) + 0.1 * g.normal(size=(5, 5))).astype(np.float32)  # siblings all alike
    nest, h = build_forest(leaves, z, mode="nesting")
    # the root proposal is one node over its three children (A, B' and its own leaf), A and B' one
    # node each over their child proposal and their own leaf: 5 leaves + 3 internal nodes
    assert nest.shape[0] == 8
    root = int(nest[leaf_of[0]])
    assert nest[root] == -1 and (nest == root).sum() == 3
    assert nest[leaf_of[1]] == nest[leaf_of[2]] != root and nest[nest[leaf_of[1]]] == root
    assert nest[leaf_of[3]] == nest[leaf_of[4]] != root and nest[nest[leaf_of[3]]] == root
    assert (h[:5] == 0).all() and (h[5:] > 0).all()
    # containment bisects the root's three children (one more internal node), and flattened with a
    # gap above every height it is the same forest as nesting
    cont, _ = build_forest(leaves, z, mode="containment")
    assert cont.shape[0] == 9
    flat, _ = build_forest(leaves, z, mode="containment", flatten_gap=2.0)
    np.testing.assert_array_equal(flat, nest)


def test_supervise_image_rejects_bad_images():
    with pytest.raises(InputError, match=r"image x: expected uint8 \[H, W, 3\] RGB"):
        supervise_image(np.zeros((10, 10), np.uint8), SupervisionConfig(), stem="x")


def test_config_validation_names_the_key():
    from h2g_points.config import load_config

    with pytest.raises(InputError, match="supervision.tree_mode"):
        load_config(overrides=["supervision.tree_mode=deep"])
    with pytest.raises(InputError, match="supervision.builtin_strategies"):
        load_config(overrides=["supervision.builtin_strategies=[colour]"])


def test_tree_mode_auto_keeps_the_nesting_of_given_masks_only():
    from h2g_points.config import load_config
    from h2g_points.supervision.pipeline import image_settings

    assert load_config().supervision.tree_mode == "auto"
    pairs = (("builtin", "spectral"), ("sam", "spectral"), ("folder", "nesting"), ("oracle", "nesting"))
    for source, mode in pairs:
        assert SupervisionConfig(proposals=source).resolved_tree_mode() == mode
        assert SupervisionConfig(proposals=source, tree_mode="spectral").resolved_tree_mode() == "spectral"
        assert (
            SupervisionConfig(proposals=source, tree_mode="containment").resolved_tree_mode() == "containment"
        )

    # 'auto' caches as the mode it runs: a work folder supervised with builtin proposals under the
    # old default 'spectral' keeps its cache, an explicit 'containment' does not share it
    class View:
        name, width, height, path = "v.png", 4, 3, None

    def key(**kw):
        return image_settings(SupervisionConfig(**kw), View(), None)["supervision"]["tree_mode"]

    assert key() == key(tree_mode="spectral") == "spectral"
    assert key(tree_mode="containment") == "containment"
    # and the image's forest is the one of the resolved mode
    img, _ = tabletop()
    auto = supervise_image(img, SupervisionConfig())
    spec = supervise_image(img, SupervisionConfig(tree_mode="spectral"))
    cont = supervise_image(img, SupervisionConfig(tree_mode="containment"))
    assert np.array_equal(auto.parents, spec.parents)
    assert not np.array_equal(cont.parents, spec.parents)


def test_tumbler_photo_gives_a_useful_hierarchy(tumbler_dir):
    img = cv2.imread(str(tumbler_dir / "images" / "1.jpg"))[:, :, ::-1].copy()
    sup = supervise_image(img, SupervisionConfig())
    check_forest(sup)
    assert sup.leaf_labels.shape == (600, 800)
    assert 10 <= sup.n_leaves <= 300 and (sup.leaf_labels < 0).mean() < 0.05
    assert sup.depths.max() >= 3  # a hierarchy, not a flat partition
    # the table (right part of the photo) and the tumbler's lid are different leaves
    assert sup.leaf_labels[300, 700] != sup.leaf_labels[330, 90]


def test_load_supervision_round_trip_and_errors(tmp_path):
    img, _ = tabletop(120, 160)
    sup = supervise_image(img, SupervisionConfig())
    sup.settings, sup.settings_hash = {"a": 1}, "abc"
    p = sup.save(tmp_path / "x.npz")
    back = load_supervision(p)
    for k in ("leaf_labels", "parents", "roots", "depths"):
        np.testing.assert_array_equal(getattr(back, k), getattr(sup, k))
        assert getattr(back, k).dtype == np.int32
    assert back.settings == {"a": 1} and back.settings_hash == "abc"
    np.savez(tmp_path / "bad.npz", leaf_labels=np.zeros((2, 2), np.int32))
    with pytest.raises(InputError, match=r"bad\.npz: expected arrays .* missing parents"):
        load_supervision(tmp_path / "bad.npz")
    (tmp_path / "junk.npz").write_bytes(b"nope")
    with pytest.raises(InputError, match=r"junk\.npz: not a readable supervision file"):
        load_supervision(tmp_path / "junk.npz")
