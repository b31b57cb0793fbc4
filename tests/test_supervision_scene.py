"""supervise_scene on a small synthetic scene: files, cache, workers, oracle and folder sources, CLI."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from h2g_points.config import load_config
from h2g_points.errors import InputError
from h2g_points.layout import WorkDir
from h2g_points.supervision.pipeline import load_supervision, supervise_scene


def cfg_with(*overrides):
    return load_config(overrides=list(overrides))


@pytest.mark.slow
def test_scene_files_cache_and_recompute(synth_scene, tmp_path):
    from h2g_points.scene import load_scene

    work = tmp_path / "work"
    cfg = cfg_with("supervision.workers=2")
    paths = supervise_scene(synth_scene, work, cfg)
    scene = load_scene(synth_scene, cfg.scene)
    assert [p.name for p in paths] == [f"{v.stem}.npz" for v in scene.views]
    for v, p in zip(scene.views, paths):
        sup = load_supervision(p)
        assert sup.leaf_labels.shape == (v.height, v.width)
        assert sup.n_leaves >= 3 and sup.depths.max() >= 2
        assert (WorkDir(work).preview_dir / f"{v.stem}.png").exists()
    stamps = [p.stat().st_mtime_ns for p in paths]
    # unchanged settings: reused (workers do not count)
    supervise_scene(synth_scene, work, cfg_with("supervision.workers=0"))
    assert [p.stat().st_mtime_ns for p in paths] == stamps
    # a changed setting: recomputed
    supervise_scene(synth_scene, work, cfg_with("supervision.workers=0", "supervision.min_leaf_area=20"))
    assert all(p.stat().st_mtime_ns != s for p, s in zip(paths, stamps))
    assert load_supervision(paths[0]).settings["supervision"]["min_leaf_area"] == 20


@pytest.mark.slow
def test_oracle_and_folder_sources(synth_scene, tmp_path):
    cfg = cfg_with("supervision.proposals=oracle", "supervision.workers=0", "supervision.preview=false")
    paths = supervise_scene(synth_scene, tmp_path / "w1", cfg)
    sup = load_supervision(paths[0])
    assert sup.n_leaves >= 3
    # the same masks as a 'folder' source give the same supervision
    folder = tmp_path / "masks"
    shutil.copytree(synth_scene / "gt" / "oracle_proposals", folder)
    cfg2 = cfg_with(
        "supervision.proposals=folder",
        f"supervision.proposals_path={folder}",
        "supervision.workers=0",
        "supervision.preview=false",
    )
    sup2 = load_supervision(supervise_scene(synth_scene, tmp_path / "w2", cfg2)[0])
    np.testing.assert_array_equal(sup.leaf_labels, sup2.leaf_labels)
    np.testing.assert_array_equal(sup.parents, sup2.parents)
    # a file for an image the scene lacks is an error naming it
    (folder / "nosuchimage.npz").write_bytes((folder / f"{paths[0].stem}.npz").read_bytes())
    with pytest.raises(InputError, match="nosuchimage.npz"):
        supervise_scene(synth_scene, tmp_path / "w3", cfg2)


@pytest.mark.slow
def test_a_crash_names_its_image(synth_scene, tmp_path):
    folder = tmp_path / "masks"
    shutil.copytree(synth_scene / "gt" / "oracle_proposals", folder)
    victim = sorted(folder.glob("*.npz"))[1]
    np.savez(victim, masks=np.zeros((2, 5, 5), bool))  # wrong size
    cfg = cfg_with(
        "supervision.proposals=folder", f"supervision.proposals_path={folder}", "supervision.workers=2"
    )
    with pytest.raises(InputError, match=rf"image {victim.stem}\.png: .*{victim.name}: masks are 5x5"):
        supervise_scene(synth_scene, tmp_path / "w", cfg)
    # no half-written outputs: only finished files are there, none under a temporary name
    sup_dir = WorkDir(tmp_path / "w").supervision_dir
    assert not list(sup_dir.glob(".*tmp*"))


@pytest.mark.slow
def test_cli_supervise(synth_scene, tmp_path, capsys):
    from h2g_points.cli import main

    work = tmp_path / "w"
    rc = main(["supervise", str(synth_scene), "--work", str(work), "--set", "supervision.workers=0"])
    assert rc == 0 and len(list((work / "supervision").glob("*.npz"))) == 3
    rc = main(["supervise", str(synth_scene), "--work", str(work), "--set", "supervision.proposals=sam"])
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith(
        "h2g-points: error: supervision.sam_checkpoint: expected a local SamModel folder"
    )
