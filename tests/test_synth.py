"""Synthetic scenes with a ground-truth hierarchy (h2g_points.scene.synth), checked through the files
they write: pycolmap reads the model, tracks agree with an independent ray caster, label maps are
nested, point labels agree with the masks, oracle damage is present but bounded, the CLI verb works."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest
import trimesh

from h2g_points.errors import InputError
from h2g_points.scene import synth
from h2g_points.scene.synth import PRESETS, OracleDamage, build_scene, make_synthetic_scene
from h2g_points.scene.synth_oracle import damage_proposals, ground_truth_masks

SMALL = dict(views=8, size=(160, 120), antialias=1, points=3000)


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("synth") / "tabletop"
    make_synthetic_scene(d, "tabletop", seed=3, **SMALL)
    return d


def _hierarchy(d: Path):
    h = json.loads((d / "gt" / "hierarchy.json").read_text())
    parent = {n["id"]: n["parent"] for n in h["nodes"]}
    level = {n["id"]: n["level"] for n in h["nodes"]}
    return h, parent, level


def _labels(d: Path, stem: str) -> list[np.ndarray]:
    out = []
    for k in range(3):
        lab = cv2.imread(str(d / "gt" / "masks" / stem / f"level_{k}.png"), cv2.IMREAD_UNCHANGED)
        assert lab is not None and lab.dtype == np.uint16
        out.append(lab)
    return out


def _observations(rec):
    """(image, point3D_id, xy) of every observation of the model."""
    for im in rec.images.values():
        for p in im.points2D:
            if p.has_point3D():
                yield im, p.point3D_id, np.asarray(p.xy)


def test_layout_and_colmap_model(scene):
    rec = pycolmap.Reconstruction(str(scene / "sparse" / "0"))
    assert rec.num_images() == SMALL["views"] and rec.num_frames() == SMALL["views"] and rec.num_rigs() == 1
    (cam,) = rec.cameras.values()
    assert cam.model == pycolmap.CameraModelId.PINHOLE
    assert (cam.width, cam.height) == SMALL["size"]
    assert np.allclose(cam.principal_point_x, 80.0) and np.allclose(cam.principal_point_y, 60.0)
    names = sorted(im.name for im in rec.images.values())
    assert names == sorted(p.name for p in (scene / "images").iterdir())
    img = cv2.imread(str(scene / "images" / names[0]))
    assert img.shape == (120, 160, 3) and img.std() > 10  # a real picture, not a flat fill
    assert rec.num_points3D() > 300
    assert all(p.track.length() >= 2 for p in rec.points3D.values())
    assert rec.compute_mean_reprojection_error() < 1e-6
    assert np.ptp(np.array([p.color for p in rec.points3D.values()]), axis=0).min() > 30  # colours taken
    meta = json.loads((scene / "gt" / "synth.json").read_text())
    assert meta["preset"] == "tabletop" and meta["seed"] == 3 and meta["points"] == rec.num_points3D()
    assert not list(scene.parent.glob(".*tmp"))  # the temporary folder is gone


def test_keypoints_are_projections_with_colmap_conventions(scene):
    """K and cam_from_world as written, pixel centres at +0.5: keypoints are the exact projections."""
    rec = pycolmap.Reconstruction(str(scene / "sparse" / "0"))
    K = rec.cameras[1].calibration_matrix()
    worst = 0.0
    for im, pid, xy in _observations(rec):
        T = im.cam_from_world().matrix()
        x = T[:, :3] @ rec.points3D[pid].xyz + T[:, 3]
        assert x[2] > 0
        uv = (K @ x)[:2] / x[2]
        worst = max(worst, float(np.abs(uv - xy).max()))
        assert 0 <= xy[0] < 160 and 0 <= xy[1] < 120
    assert worst < 1e-6


def test_masks_nested_and_background_consistent(scene):
    h, parent, level = _hierarchy(scene)
    assert h["levels"] == ["group", "object", "part"]
    ids = [n["id"] for n in h["nodes"]]
    assert len(set(ids)) == len(ids) and min(ids) > 0
    for n in h["nodes"]:
        assert (n["parent"] is None) == (n["level"] == 0)
        if n["parent"] is not None:
            assert level[n["parent"]] == n["level"] - 1
    # the floor and the walls are one background node at every level, in one chain each
    for name in ("floor", "walls"):
        chain = [n for n in h["nodes"] if n["name"].split(".")[0] == name]
        assert [n["level"] for n in chain] == [0, 1, 2] and all(n["background"] for n in chain)
        assert parent[chain[2]["id"]] == chain[1]["id"] and parent[chain[1]["id"]] == chain[0]["id"]
    # every object has at least one part; some object has several (mug, lamp, chair, table, ...)
    children = {}
    for n in h["nodes"]:
        children.setdefault(n["parent"], []).append(n["id"])
    assert all(i in children for i in ids if level[i] < 2)
    assert max(len(children[i]) for i in ids if level[i] == 1) >= 2
    lut = np.zeros(max(ids) + 1, np.int64)
    for i, p in parent.items():
        lut[i] = p or 0
    for im in sorted((scene / "images").iterdir()):
        labs = _labels(scene, im.stem)
        assert all(lab.shape == (120, 160) for lab in labs)
        assert all((lab > 0).all() for lab in labs)  # the room is closed: every pixel has a label
        for k in range(3):
            assert np.isin(np.unique(labs[k]), [i for i in ids if level[i] == k]).all()
        assert (lut[labs[2]] == labs[1]).all() and (lut[labs[1]] == labs[0]).all()
        assert len(np.unique(labs[2])) > len(np.unique(labs[0]))


def test_point_labels_agree_with_masks_and_model(scene):
    rec = pycolmap.Reconstruction(str(scene / "sparse" / "0"))
    gt = np.load(scene / "gt" / "point_labels.npz")
    assert gt["xyz"].dtype == np.float32 and gt["labels"].dtype == np.int32
    assert gt["labels"].shape == (rec.num_points3D(), 3)
    assert sorted(gt["point3D_ids"].tolist()) == sorted(rec.points3D)
    row = {int(i): r for r, i in enumerate(gt["point3D_ids"])}
    xyz = np.array([rec.points3D[int(i)].xyz for i in gt["point3D_ids"]])
    assert np.abs(xyz - gt["xyz"]).max() < 1e-5
    _, parent, _ = _hierarchy(scene)
    for r in range(len(gt["labels"])):  # point labels are nested too
        a, b, c = gt["labels"][r]
        assert parent[int(c)] == b and parent[int(b)] == a
    K = rec.cameras[1].calibration_matrix()
    agree, total = np.zeros(3), 0
    for im in rec.images.values():
        labs = _labels(scene, Path(im.name).stem)
        rows = np.array([row[p.point3D_id] for p in im.points2D if p.has_point3D()])
        T = im.cam_from_world().matrix()
        x = gt["xyz"][rows].astype(np.float64) @ T[:, :3].T + T[:, 3]
        uv = np.floor((x @ K.T)[:, :2] / x[:, 2:]).astype(int)
        agree += [(labs[k][uv[:, 1], uv[:, 0]] == gt["labels"][rows, k]).sum() for k in range(3)]
        total += len(rows)
    assert total > 1000
    assert (agree / total > 0.9).all(), agree / total  # misses are on silhouettes and part borders


def _independent_world(preset, seed, views, size):
    """The same geometry, rebuilt, for trimesh's pure-Python ray caster (not the Embree one)."""
    p, layout, cams = build_scene(preset, seed, views, size)
    mesh = trimesh.util.concatenate([part.mesh for part in layout.parts()])
    return mesh, cams


def test_tracks_are_exactly_the_unoccluded_views(scene):
    """A point's track lists the views in which it projects into the image and nothing is in front
    of it (checked with trimesh's rtree ray caster), except views that see its surface edge-on."""
    from trimesh.ray.ray_triangle import RayMeshIntersector

    rec = pycolmap.Reconstruction(str(scene / "sparse" / "0"))
    mesh, cams = _independent_world("tabletop", 3, SMALL["views"], SMALL["size"])
    caster = RayMeshIntersector(mesh)
    name_to_view = {f"frame_{i:04d}.png": i for i in range(len(cams))}
    rng = np.random.default_rng(0)
    pids = rng.choice(sorted(rec.points3D), size=120, replace=False)
    mismatched, checked = 0, 0
    for pid in pids:
        pt = rec.points3D[int(pid)]
        track = {name_to_view[rec.images[e.image_id].name] for e in pt.track.elements}
        for v, cam in enumerate(cams):
            uv, z = cam.project(pt.xyz[None])
            inside = z[0] > 0.05 and 0 <= uv[0, 0] < cam.width and 0 <= uv[0, 1] < cam.height
            c = cam.center
            d = pt.xyz - c
            dist = np.linalg.norm(d)
            tri, ray, loc = caster.intersects_id(
                c[None], (d / dist)[None], multiple_hits=True, return_locations=True
            )
            t = np.linalg.norm(loc - c, axis=1)
            unoccluded = len(t) > 0 and t.min() > dist - (2e-3 + 1e-3 * dist)
            expected = inside and unoccluded
            if expected and v not in track:  # allowed only edge-on: the surface normal at the point
                own = tri[np.argmin(np.abs(t - dist))]
                expected = abs(mesh.face_normals[own] @ (d / dist)) > 0.15 + 1e-3
            checked += 1
            mismatched += expected != (v in track)
    assert checked == 120 * len(cams)
    assert mismatched <= 0.01 * checked, mismatched


def test_label_maps_follow_colmap_pixel_centres(scene):
    """On part borders (where half a pixel matters) the label of pixel (i, j) is the part hit by the
    ray that pycolmap's own camera model casts through (j + 0.5, i + 0.5), found with trimesh's
    pure-Python ray caster."""
    from trimesh.ray.ray_triangle import RayMeshIntersector

    p, layout, cams = build_scene("tabletop", 3, SMALL["views"], SMALL["size"])
    parts = layout.parts()
    mesh = trimesh.util.concatenate([part.mesh for part in parts])
    face_node = np.concatenate(
        [np.full(len(part.mesh.faces), n) for part, n in zip(parts, synth.hierarchy_of(layout)[1][:, 2])]
    )
    caster = RayMeshIntersector(mesh)
    rec = pycolmap.Reconstruction(str(scene / "sparse" / "0"))
    cam = rec.cameras[1]
    rng = np.random.default_rng(1)
    agree = total = 0
    for im in list(rec.images.values())[:3]:
        lab = _labels(scene, Path(im.name).stem)[2]
        border = np.zeros(lab.shape, bool)
        border[:, 1:] |= lab[:, 1:] != lab[:, :-1]
        border[1:] |= lab[1:] != lab[:-1]
        ii, jj = np.nonzero(border)
        pick = rng.choice(len(ii), size=min(150, len(ii)), replace=False)
        ii, jj = ii[pick], jj[pick]
        xy = cam.cam_from_img(np.stack([jj + 0.5, ii + 0.5], axis=1).astype(np.float64))
        T = im.cam_from_world().matrix()
        d = np.concatenate([xy, np.ones((len(xy), 1))], axis=1) @ T[:, :3]
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        c = -T[:, :3].T @ T[:, 3]
        tri = caster.intersects_first(np.repeat(c[None], len(d), 0), d)
        agree += int((face_node[tri] == lab[ii, jj]).sum())
        total += len(ii)
    assert agree >= 0.97 * total, (agree, total)


def test_deterministic_per_seed(scene, tmp_path):
    again = tmp_path / "again"
    make_synthetic_scene(again, "tabletop", seed=3, **SMALL)
    files = sorted(p.relative_to(scene) for p in scene.rglob("*") if p.is_file() and p.name != "synth.json")
    assert files == sorted(
        p.relative_to(again) for p in again.rglob("*") if p.is_file() and p.name != "synth.json"
    )
    for f in files:
        assert (scene / f).read_bytes() == (again / f).read_bytes(), f
    other = tmp_path / "other"
    make_synthetic_scene(other, "tabletop", seed=4, **SMALL)
    a = cv2.imread(str(scene / "images" / "frame_0000.png")).astype(int)
    b = cv2.imread(str(other / "images" / "frame_0000.png")).astype(int)
    assert np.abs(a - b).mean() > 5
    assert (scene / "gt" / "hierarchy.json").read_text() != (other / "gt" / "hierarchy.json").read_text() or (
        np.load(scene / "gt" / "point_labels.npz")["xyz"].shape
        != np.load(other / "gt" / "point_labels.npz")["xyz"].shape
    )


def _angular_span(cams, center) -> float:
    a = np.sort(np.array([np.arctan2(*(c.center[:2] - center[:2])[::-1]) for c in cams]))
    gaps = np.diff(np.concatenate([a, a[:1] + 2 * np.pi]))
    return float(2 * np.pi - gaps.max())


def test_presets_differ_in_layout_count_and_camera_path():
    assert {"tabletop", "cluttered"} <= set(PRESETS)
    counts = {}
    for name in ("tabletop", "cluttered"):
        spans, heights, objects = [], [], []
        for seed in range(3):
            p, layout, cams = build_scene(name, seed, views=24, size=(64, 48))
            assert len(cams) == 24 and p.views == 24
            objects.append(sum(len(g.objects) for g in layout.groups if not g.background))
            spans.append(_angular_span(cams, layout.center))
            z = np.array([c.center[2] for c in cams])
            heights.append(np.ptp(z))
            tables = [o for g in layout.groups for o in g.objects if o.kind == "table"]
            assert len(tables) == PRESETS[name].tables
            nodes, _ = synth.hierarchy_of(layout)
            for k in range(3):  # names are unique within a level
                names = [n["name"] for n in nodes if n["level"] == k]
                assert len(set(names)) == len(names), names
        counts[name] = (np.mean(objects), np.mean(spans), np.mean(heights))
        assert min(heights) > 0.3  # the camera height varies along the path
    assert counts["cluttered"][0] > counts["tabletop"][0] + 2
    assert counts["tabletop"][1] > np.radians(330)  # an orbit all around
    assert counts["cluttered"][1] < np.radians(180)  # a forward-facing arc
    # seeds vary the placement and the colours
    _, l0, _ = build_scene("tabletop", 0, views=4, size=(64, 48))
    _, l1, _ = build_scene("tabletop", 1, views=4, size=(64, 48))
    assert not np.allclose(
        l0.groups[2].objects[0].parts[0].mesh.bounds, l1.groups[2].objects[0].parts[0].mesh.bounds
    )
    assert not np.allclose(
        l0.groups[0].objects[0].parts[0].material.color, l1.groups[0].objects[0].parts[0].material.color
    )


def _best_iou(gt: np.ndarray, props: np.ndarray) -> np.ndarray:
    g = gt.reshape(len(gt), -1).astype(np.float32)
    p = props.reshape(len(props), -1).astype(np.float32)
    inter = g @ p.T
    union = g.sum(1)[:, None] + p.sum(1)[None] - inter
    return (inter / np.maximum(union, 1)).max(axis=1)


def test_oracle_damage_present_but_bounded(scene):
    best, n_gt, n_prop, exact = [], 0, 0, 0
    for im in sorted((scene / "images").iterdir()):
        labs = _labels(scene, im.stem)
        gt, ids, _ = ground_truth_masks(labs, OracleDamage().min_area)
        with np.load(scene / "gt" / "oracle_proposals" / f"{im.stem}.npz") as f:
            props, src = f["masks"], f["source_ids"]
        assert props.dtype == bool and props.shape[1:] == (120, 160) and len(src) == len(props)
        assert np.isin(src, ids).all()
        iou = _best_iou(gt, props)
        best.append(iou)
        exact += int((iou == 1.0).sum())
        n_gt += len(gt)
        n_prop += len(props)
    best = np.concatenate(best)
    assert n_gt > 50
    assert np.median(best) > 0.85  # most masks survive nearly intact
    assert (best > 0.5).mean() > 0.75
    assert exact < 0.85 * n_gt  # ... but many are damaged
    assert (best < 0.5).sum() > 0  # and some are missing or badly split/merged
    assert n_prop > n_gt  # over-segmentation adds fragments


def test_oracle_damage_kinds_and_scale(scene):
    labs = _labels(scene, "frame_0000")
    gt, ids, levels = ground_truth_masks(labs, 16)
    # identical regions (the floor at three levels) are proposed once
    assert len({np.packbits(m).tobytes() for m in gt}) == len(gt)
    none = OracleDamage().scaled(0.0)
    props, src = damage_proposals(labs, none, np.random.default_rng(0))
    assert len(props) == len(gt) and (_best_iou(gt, props) == 1.0).all()
    for kind, check in (
        ("erode", lambda g, p: p.sum() < g.sum() and (p <= g).all()),
        ("dilate", lambda g, p: p.sum() > g.sum() and (g <= p).all()),
    ):
        dmg = OracleDamage(**{**none.todict(), kind: 1.0})
        props, src = damage_proposals(labs, dmg, np.random.default_rng(1))
        for p, s in zip(props, src):
            g = gt[list(ids).index(s)]
            assert check(g, p), kind
    # splits give two disjoint halves of a mask
    props, src = damage_proposals(
        labs, OracleDamage(**{**none.todict(), "split": 1.0}), np.random.default_rng(2)
    )
    assert len(props) > len(gt)
    for s in np.unique(src):
        pieces = props[src == s]
        assert not np.logical_and.reduce(pieces, axis=0).any() or len(pieces) == 1
        assert (np.logical_or.reduce(pieces, axis=0) <= gt[list(ids).index(s)]).all()
    # merges unite a mask with a touching one of the same level
    props, src = damage_proposals(
        labs, OracleDamage(**{**none.todict(), "merge": 1.0}), np.random.default_rng(3)
    )
    grown = [p.sum() > gt[list(ids).index(s)].sum() for p, s in zip(props, src)]
    assert any(grown)
    # missing masks
    props, _ = damage_proposals(
        labs, OracleDamage(**{**none.todict(), "missing": 1.0}), np.random.default_rng(4)
    )
    assert len(props) == 0
    # over-segmentation: fragments tile their mask
    props, src = damage_proposals(
        labs, OracleDamage(**{**none.todict(), "oversegment": 1.0}), np.random.default_rng(5)
    )
    assert len(props) >= 2 * len(gt)
    # deterministic per generator seed, different for another seed
    a, _ = damage_proposals(labs, OracleDamage(), np.random.default_rng(7))
    b, _ = damage_proposals(labs, OracleDamage(), np.random.default_rng(7))
    c, _ = damage_proposals(labs, OracleDamage(), np.random.default_rng(8))
    assert a.shape == b.shape and (a == b).all()
    assert a.shape != c.shape or (a != c).any()
    with pytest.raises(InputError, match="missing"):
        OracleDamage(missing=1.5).validate()


def test_bad_arguments_raise_one_line(tmp_path):
    cases = [
        (dict(preset="nope"), "--preset"),
        (dict(views=1), "--views"),
        (dict(size=(10, 10)), "--size"),
        (dict(seed=-1), "--seed"),
        (dict(damage=OracleDamage(erode=0.8, dilate=0.8)), "erode"),
    ]
    for kwargs, word in cases:
        with pytest.raises(InputError) as e:
            make_synthetic_scene(tmp_path / "x", **kwargs)
        assert word in str(e.value) and "\n" not in str(e.value)
        assert not (tmp_path / "x").exists()
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("mine")
    for overwrite in (False, True):  # never replaces a folder that is not a synthetic scene
        with pytest.raises(InputError, match="SCENE_DIR"):
            make_synthetic_scene(tmp_path / "other", overwrite=overwrite, **SMALL)
    assert (tmp_path / "other" / "notes.txt").read_text() == "mine"


def test_failure_leaves_no_partial_scene(tmp_path, monkeypatch):
    def boom(*a, **k):
        raise RuntimeError("disk full")

    monkeypatch.setattr(synth, "_reconstruction", boom)
    with pytest.raises(RuntimeError):
        make_synthetic_scene(
            tmp_path / "s", "tabletop", seed=0, views=3, size=(48, 36), antialias=1, points=300
        )
    assert list(tmp_path.iterdir()) == []


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "h2g_points", *args], capture_output=True, text=True)


def test_cli_help_names_every_preset():
    r = _cli("synth", "--help")
    assert r.returncode == 0
    for name in PRESETS:
        assert name in r.stdout
    assert "--damage" in r.stdout and "--overwrite" in r.stdout


def test_cli_synth_and_overwrite(tmp_path):
    d = tmp_path / "s"
    r = _cli("synth", str(d), "--preset", "cluttered", "--views", "3", "--size", "64x48", "--seed", "2")
    assert r.returncode == 0, r.stderr
    assert "cluttered" in r.stdout and (d / "sparse" / "0" / "points3D.bin").exists()
    assert len(list((d / "gt" / "oracle_proposals").iterdir())) == 3
    r = _cli("synth", str(d), "--views", "3", "--size", "64x48")
    assert r.returncode == 2 and "--overwrite" in r.stderr and r.stderr.strip().count("\n") == 0
    r = _cli(
        "synth", str(d), "--views", "2", "--size", "64x48", "--overwrite", "--no-oracle", "--damage", "0"
    )
    assert r.returncode == 0, r.stderr
    assert len(list((d / "images").iterdir())) == 2 and not (d / "gt" / "oracle_proposals").exists()
    assert not list(tmp_path.glob(".*"))  # no temporary or old folders left


@pytest.mark.parametrize(
    "args, word",
    [
        (["--preset", "nope"], "--preset"),
        (["--views", "1"], "--views"),
        (["--size", "12x12"], "--size"),
        (["--size", "big"], "--size"),
        (["--damage", "-1"], "--damage"),
    ],
)
def test_cli_bad_arguments_exit_2(tmp_path, args, word):
    r = _cli("synth", str(tmp_path / "s"), *args)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    last = r.stderr.strip().splitlines()[-1]
    assert last.startswith("h2g-points") and word in last
    assert not (tmp_path / "s").exists()


def test_loads_with_load_scene(scene):
    import h2g_points.scene as scene_pkg

    if not hasattr(scene_pkg, "load_scene"):
        pytest.skip("h2g_points.scene.load_scene has not landed yet")
    s = scene_pkg.load_scene(scene, None)
    rec = pycolmap.Reconstruction(str(scene / "sparse" / "0"))
    assert len(s.views) == SMALL["views"] and len(s.points.xyz) == rec.num_points3D()
    by_name = {im.name: im for im in rec.images.values()}
    for v in s.views:
        im = by_name[v.name]
        assert np.allclose(v.K, rec.cameras[1].calibration_matrix())
        assert np.allclose(v.cam_from_world[:3], im.cam_from_world().matrix())
        assert v.image.shape == (120, 160, 3)


@pytest.mark.slow
def test_demo_size_scene_has_several_thousand_points(tmp_path):
    s = make_synthetic_scene(tmp_path / "demo", "tabletop", seed=0, views=24, size=(320, 240), antialias=1)
    assert s.points > 3000 and s.mean_track_length > 4
    rec = pycolmap.Reconstruction(str(tmp_path / "demo" / "sparse" / "0"))
    assert rec.num_points3D() == s.points


def test_without_embreex_trimesh_casts_the_same_view(monkeypatch):
    """Where embreex is missing (it is x86_64-only) the scenes are cast by trimesh's own ray caster
    (about 100x slower): the same part at every pixel, the same image."""
    from h2g_points.scene.synth_render import World, render_view

    _, layout, cams = build_scene(PRESETS["tabletop"], 0, 2, (40, 30))
    parts = layout.parts()

    def render(world):
        return render_view(world, cams[1], layout.light, 2.4, 0.22, 1, np.random.default_rng(3))

    monkeypatch.setitem(sys.modules, "trimesh.ray.ray_pyembree", None)  # "import" raises ImportError
    fallback = World(parts)
    assert fallback.caster == "trimesh"
    with pytest.raises(InputError, match="embreex"):
        World(parts, caster="embree")
    img, part = render(fallback)
    monkeypatch.undo()
    pytest.importorskip("embreex")
    embree = World(parts)
    assert embree.caster == "embree"
    ref_img, ref_part = render(embree)
    assert (part >= 0).all() and len(np.unique(part)) >= 10  # the room's walls close every ray
    # measured: identical; Embree intersects in float32, so a pixel on a silhouette might differ
    assert (part != ref_part).sum() <= 1
    assert np.abs(img.astype(int) - ref_img).mean() < 0.05
