"""GARField's layout: COCO RLE and polygons, nerfstudio cameras, and the reader/writer round trip."""

from __future__ import annotations

import json

import numpy as np
import pytest
from _eval_plane import label_maps, make_cameras

from h2g_points.errors import InputError
from h2g_points.eval.garfield import (
    cam_from_world_opencv,
    camera_to_world_gl,
    decode_segmentation,
    polygons_decode,
    project,
    read_camera_path,
    read_query_set,
    read_query_sets,
    read_transform,
    rle_decode,
    rle_encode,
    write_camera_path,
    write_query_set,
)
from h2g_points.utils.rle import counts_to_string as _counts_to_string
from h2g_points.utils.rle import mask_to_counts as _mask_to_counts
from h2g_points.utils.rle import string_to_counts as _string_to_counts


@pytest.mark.parametrize(
    "counts, text",
    [([3, 2, 1], "321"), ([3, 2, 1, 4], "3212"), ([3, 5, 1, 2], "351M"), ([100], "T3"), ([0, 1], "01")],
)
def test_rle_strings_by_hand(counts, text):
    # worked by hand from the COCO mask API's rleToString (5 bits a char, +48, delta to counts[i-2])
    assert _counts_to_string(counts) == text
    assert _string_to_counts(text) == counts


def test_rle_is_column_major_and_starts_with_zeros():
    m = np.array([[1, 0, 0], [1, 1, 0]], bool)
    assert _mask_to_counts(m) == [0, 2, 1, 1, 2]
    np.testing.assert_array_equal(rle_decode({"size": [2, 3], "counts": [0, 2, 1, 1, 2]}), m)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_rle_round_trip(seed):
    rng = np.random.default_rng(seed)
    for shape in [(1, 1), (7, 5), (40, 33)]:
        for m in [rng.random(shape) < 0.5, np.zeros(shape, bool), np.ones(shape, bool)]:
            m = m.copy()
            m[: shape[0] // 2, : shape[1] // 2] = True  # long runs -> multi-char and negative deltas
            rle = rle_encode(m)
            assert rle["size"] == list(shape) and isinstance(rle["counts"], str)
            np.testing.assert_array_equal(rle_decode(rle), m)
            np.testing.assert_array_equal(rle_decode({**rle, "counts": rle["counts"].encode()}), m)


def test_rle_errors_are_named():
    with pytest.raises(InputError, match="sum to"):
        rle_decode({"size": [2, 2], "counts": [1, 1]}, "groundtruth.json: annotations[0].segmentation")
    with pytest.raises(InputError, match="annotations"):
        rle_decode({"counts": "01"}, "groundtruth.json: annotations[3]")
    with pytest.raises(InputError, match="image's"):
        decode_segmentation(rle_encode(np.ones((3, 4), bool)), 4, 3)


def test_polygons_by_pixel_centres():
    rect = polygons_decode([[0, 0, 10, 0, 10, 5, 0, 5]], 8, 12)
    assert rect.sum() == 50 and rect[:5, :10].all()
    # a right triangle: centres (x+0.5, y+0.5) with x + y < 9 on a 10x10 grid
    tri = polygons_decode([[0, 0, 10, 0, 0, 10]], 10, 10)
    yy, xx = np.mgrid[:10, :10]
    np.testing.assert_array_equal(tri, (xx + 0.5) + (yy + 0.5) < 10)
    # two parts of one annotation are merged; a flat list is one polygon
    two = decode_segmentation([[0, 0, 2, 0, 2, 2, 0, 2], [5, 5, 7, 5, 7, 7, 5, 7]], 8, 8)
    assert two.sum() == 8
    np.testing.assert_array_equal(decode_segmentation([0, 0, 10, 0, 10, 5, 0, 5], 8, 12), rect)
    with pytest.raises(InputError, match=r"segmentation\[0\]"):
        polygons_decode([[0, 0, 1, 1]], 4, 4)


def _similarity(seed=0, scale=2.5):
    rng = np.random.default_rng(seed)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.linalg.det(q))
    t = np.eye(4)
    t[:3, :3] = scale * q
    t[:3, 3] = rng.normal(size=3)
    return t


def test_nerfstudio_camera_axes():
    # a nerfstudio camera at the origin looks down -z, with +y up in the image
    cams = read_camera_path_from_entries([np.eye(4)], fov=90.0, w=40, h=20)
    cam = cams[0]
    assert cam.K[0, 0] == pytest.approx(10.0) and cam.K[0, 2] == 20.0 and cam.K[1, 2] == 10.0
    uv, z = project(np.array([[0, 0, -5.0], [1, 0, -5.0], [0, 1, -5.0]]), cam.K, cam.cam_from_world)
    assert np.all(z > 0)
    np.testing.assert_allclose(uv[0], [20, 10])
    assert uv[1, 0] > 20 and uv[1, 1] == pytest.approx(10)  # +x is right
    assert uv[2, 1] < 10 and uv[2, 0] == pytest.approx(20)  # +y is up (smaller row)


def read_camera_path_from_entries(c2ws, fov, w, h, tmp=None):
    import tempfile
    from pathlib import Path

    d = Path(tempfile.mkdtemp()) if tmp is None else tmp
    data = {
        "render_width": w,
        "render_height": h,
        "camera_path": [{"camera_to_world": np.asarray(c).ravel().tolist(), "fov": fov} for c in c2ws],
    }
    (d / "camera_path.json").write_text(json.dumps(data))
    return read_camera_path(d / "camera_path.json", np.eye(4))


def test_camera_conversion_round_trip_projects_to_the_same_pixel(tmp_path):
    cams = make_cameras(3)
    t = _similarity()
    for cam in cams:
        c2w_gl = camera_to_world_gl(cam.cam_from_world, t)
        np.testing.assert_allclose(c2w_gl[:3, :3] @ c2w_gl[:3, :3].T, np.eye(3), atol=1e-12)
        np.testing.assert_allclose(cam_from_world_opencv(c2w_gl, t), cam.cam_from_world, atol=1e-10)
    write_camera_path(tmp_path / "camera_path.json", cams, t)
    back = read_camera_path(tmp_path / "camera_path.json", t)
    pts = np.array([[0.3, -0.2, 5.0], [-1.5, 0.4, 6.0], [1.0, 0.0, 4.0]])
    for a, b in zip(cams, back):
        np.testing.assert_allclose(b.K, a.K, atol=1e-9)
        np.testing.assert_allclose(b.cam_from_world, a.cam_from_world, atol=1e-10)
        np.testing.assert_allclose(
            project(pts, b.K, b.cam_from_world)[0], project(pts, a.K, a.cam_from_world)[0], atol=1e-8
        )
    # the same point expressed in GARField space projects there through nerfstudio's own convention
    garfield_from_colmap = np.linalg.inv(t)
    raw = json.loads((tmp_path / "camera_path.json").read_text())["camera_path"][0]
    c2w_gl = np.array(raw["camera_to_world"]).reshape(4, 4)
    p_g = (garfield_from_colmap @ np.append(pts[0], 1.0))[:3]
    cam_gl = np.linalg.inv(c2w_gl) @ np.append(p_g, 1.0)  # GL camera: x right, y up, -z forward
    f = 0.5 * cams[0].height / np.tan(np.deg2rad(raw["fov"]) / 2)
    x = cams[0].width / 2 + f * cam_gl[0] / -cam_gl[2]
    y = cams[0].height / 2 - f * cam_gl[1] / -cam_gl[2]
    np.testing.assert_allclose([x, y], project(pts[:1], cams[0].K, cams[0].cam_from_world)[0][0], atol=1e-8)


def test_read_transform_variants(tmp_path):
    t = _similarity(1, scale=1.7)
    (tmp_path / "a.json").write_text(json.dumps(t.tolist()))
    (tmp_path / "b.json").write_text(json.dumps({"colmap_from_garfield": t[:3].tolist()}))
    ns_from_data = np.linalg.inv(t)
    s = np.cbrt(np.linalg.det(ns_from_data[:3, :3]))
    dp = {"transform": (ns_from_data[:3] / np.array([[s], [s], [s]])).tolist(), "scale": s}
    (tmp_path / "c.json").write_text(json.dumps(dp))
    for n in "abc":
        np.testing.assert_allclose(read_transform(tmp_path / f"{n}.json"), t, atol=1e-10)
    (tmp_path / "bad.json").write_text(json.dumps([[1, 0], [0, 1]]))
    with pytest.raises(InputError, match="bad.json"):
        read_transform(tmp_path / "bad.json")
    with pytest.raises(InputError, match="not found"):
        read_transform(tmp_path / "none.json")


def _write_plane_query(folder, n_views=3, t=None):
    cams = make_cameras(n_views)
    maps = [label_maps(c) for c in cams]
    # query at x = -0.5 on the plane: coarse node 1, fine node 4; click = a pixel showing node 4
    clicks = []
    for m in maps:
        r, c = np.argwhere(m[1] == 4)[len(np.argwhere(m[1] == 4)) // 2]
        clicks.append((c + 0.5, r + 0.5))
    masks = {0: [m[0] == 1 for m in maps], 1: [m[1] == 4 for m in maps]}
    write_query_set(folder, cams, clicks, masks, {0: "coarse", 1: "fine"}, t)
    return cams, clicks, masks


def test_query_set_round_trip(tmp_path):
    t = _similarity(2)
    cams, clicks, masks = _write_plane_query(tmp_path / "q", t=t)
    qs = read_query_set(tmp_path / "q")  # the writer's colmap_from_garfield.json is found
    assert qs.levels == ["coarse", "fine"]
    assert qs.clicks == [tuple(c) for c in clicks]
    for k, name in enumerate(["coarse", "fine"]):
        for a, b in zip(qs.masks[name], masks[k]):
            np.testing.assert_array_equal(a, b)
    for a, b in zip(qs.cameras, cams):
        np.testing.assert_allclose(a.cam_from_world, b.cam_from_world, atol=1e-10)
    assert [len(v) for v in qs.all_masks] == [2, 2, 2]
    # a folder of query folders is several query sets
    _write_plane_query(tmp_path / "q2", t=t)
    assert len(read_query_sets(tmp_path)) == 2


def test_query_set_with_polygons_levels_by_name_and_one_click(tmp_path):
    cams = make_cameras(2)
    write_camera_path(tmp_path / "camera_path.json", cams)
    gt = {
        "images": [{"id": i, "width": 64, "height": 48} for i in range(2)],
        "categories": [{"id": 0, "name": "coarse"}, {"id": 2, "name": "fine"}],
        "annotations": [
            {"image_id": 0, "category_id": 2, "segmentation": [[0, 0, 10, 0, 10, 5, 0, 5]]},
            {"image_id": 0, "category_id": 2, "segmentation": [[20, 20, 30, 20, 30, 30, 20, 30]]},
            {"image_id": 1, "category_id": 0, "segmentation": rle_encode(np.ones((48, 64), bool))},
        ],
    }
    (tmp_path / "groundtruth.json").write_text(json.dumps(gt))
    (tmp_path / "experiment_info.json").write_text(
        json.dumps({"click_position": [3, 2], "levels": ["fine", 0]})
    )
    qs = read_query_set(tmp_path, np.eye(4))
    assert qs.levels == ["fine", "coarse"]
    assert qs.clicks == [(3.0, 2.0), (3.0, 2.0)]
    assert qs.masks["fine"][0].sum() == 50 + 100 and qs.masks["fine"][1] is None
    assert qs.masks["coarse"][1].all() and qs.masks["coarse"][0] is None


def test_bad_layouts_name_the_file(tmp_path):
    _write_plane_query(tmp_path / "q")
    q = tmp_path / "q"
    (q / "colmap_from_garfield.json").unlink()
    with pytest.raises(InputError, match="--transform"):
        read_query_set(q)
    info = json.loads((q / "experiment_info.json").read_text())
    (q / "experiment_info.json").write_text(
        json.dumps({**info, "click_position": info["click_position"][:2]})
    )
    with pytest.raises(
        InputError, match=r"experiment_info.json: click_position: expected one \[x, y\] per view"
    ):
        read_query_set(q, np.eye(4))
    (q / "experiment_info.json").write_text(json.dumps({**info, "click_position": [[1000, 1]] * 3}))
    with pytest.raises(InputError, match="inside"):
        read_query_set(q, np.eye(4))
    (q / "experiment_info.json").write_text(json.dumps(info))
    gt = json.loads((q / "groundtruth.json").read_text())
    gt["annotations"][0]["image_id"] = 9
    (q / "groundtruth.json").write_text(json.dumps(gt))
    with pytest.raises(InputError, match=r"groundtruth.json: annotations\[0\].image_id = 9"):
        read_query_set(q, np.eye(4))
    (q / "groundtruth.json").write_text("{not json")
    with pytest.raises(InputError, match="groundtruth.json: not valid JSON"):
        read_query_set(q, np.eye(4))
    (q / "groundtruth.json").unlink()
    with pytest.raises(InputError, match="groundtruth.json: file not found"):
        read_query_set(q, np.eye(4))
    cp = json.loads((q / "camera_path.json").read_text())
    cp["camera_path"][1]["fov"] = -3
    (q / "camera_path.json").write_text(json.dumps(cp))
    with pytest.raises(InputError, match=r"camera_path\[1\].fov"):
        read_query_set(q, np.eye(4))
    with pytest.raises(InputError, match="expected a GARField query folder"):
        read_query_sets(tmp_path / "q" / "nothing")


@pytest.mark.filterwarnings("ignore:__array__ implementation:DeprecationWarning")  # pycocotools on numpy 2
@pytest.mark.parametrize("seed", [0, 1])
def test_rle_and_polygons_agree_with_pycocotools(seed):
    mu = pytest.importorskip("pycocotools.mask")
    rng = np.random.default_rng(seed)
    m = rng.random((40, 33)) < 0.5
    m[:20, :16] = True
    ref = mu.encode(np.asfortranarray(m.astype(np.uint8)))
    assert rle_encode(m)["counts"] == ref["counts"].decode("ascii")
    np.testing.assert_array_equal(rle_decode({"size": [40, 33], "counts": ref["counts"]}), m)
    # polygons: the same pixels up to ones that the boundary passes through
    ang = np.sort(rng.uniform(0, 2 * np.pi, 8))
    rad = rng.uniform(4, 9, 8)
    poly = np.stack([10 + rad * np.cos(ang), 10 + rad * np.sin(ang)], axis=1).ravel().tolist()  # star-shaped
    theirs = mu.decode(mu.merge(mu.frPyObjects([poly], 20, 20))).astype(bool)
    mine = polygons_decode([poly], 20, 20)
    assert theirs.sum() > 20 and np.count_nonzero(theirs ^ mine) <= 0.1 * theirs.sum() + 2
    rect = [0, 0, 10, 0, 10, 5, 0, 5]
    np.testing.assert_array_equal(
        polygons_decode([rect], 8, 12), mu.decode(mu.merge(mu.frPyObjects([rect], 8, 12))).astype(bool)
    )
