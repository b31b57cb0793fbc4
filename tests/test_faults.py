"""The fault suite (issue 16): every stage is killed with SIGKILL at a random point of its run (a
subprocess), the same command is run again, and the result must equal an uninterrupted run with no
temporary or mixed file left; and what a rerun says and does when settings change.

The scene is ``h2g-points synth DIR --views 8 --size 128x96`` with a config of 160 iterations per
training stage (about 30 s of CPU for the reference run). The kill times are drawn with a fixed seed
(``H2G_FAULT_SEED`` picks another) inside the stage's own run time, measured on the reference."""

from __future__ import annotations

import json
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from _reliability import leftovers, one_error_line

from h2g_points.errors import InputError
from h2g_points.layout import OutDir, WorkDir
from h2g_points.utils.io import read_npz

pytestmark = pytest.mark.slow

CONFIG = """\
num_threads: 1
scene: {densify_to: 0}
supervision: {proposals: oracle, workers: 1}
colour: {iterations: 160, densify_from: 20, densify_until: 120, densify_every: 20, checkpoint_every: 20,
         max_splats: 6000}
grouping: {iterations: 160, rays_per_iter: 1024, warmup: 20, checkpoint_every: 20, pool_per_view: 8192}
export: {superpoints: 400}
"""
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "OMP_WAIT_POLICY": "PASSIVE", "H2G_PROGRESS": "0"}
RNG = random.Random(int(os.environ.get("H2G_FAULT_SEED", "16")))


def h2g(*args) -> list[str]:
    return [sys.executable, "-m", "h2g_points", *(str(a) for a in args)]


def run(argv, ok: bool = True) -> subprocess.CompletedProcess:
    r = subprocess.run(argv, capture_output=True, text=True, env=ENV)
    if ok:
        assert r.returncode == 0, r.stderr
    return r


def kill_after(argv, delay: float) -> bool:
    """Start ``argv``, SIGKILL it after ``delay`` seconds; False if it had finished by then."""
    return _kill_later(
        subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=ENV), delay
    )


def kill_when(argv, path: Path, then: float) -> bool:
    """Start ``argv``, wait until ``path`` exists, SIGKILL it ``then`` seconds later; False if it
    had finished by then."""
    p = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=ENV)
    while not path.exists() and p.poll() is None:
        time.sleep(0.02)
    return _kill_later(p, then)


def _kill_later(p: subprocess.Popen, delay: float) -> bool:
    try:
        p.wait(timeout=delay)
        return False
    except subprocess.TimeoutExpired:
        p.send_signal(signal.SIGKILL)
        p.wait()
        return True


@pytest.fixture(autouse=True)
def _keep_threads():
    import torch

    n = torch.get_num_threads()
    yield
    torch.set_num_threads(n)


@dataclass
class Reference:
    root: Path
    scene: Path
    config: Path
    out: OutDir  # the layout of 'run': OUT/work is the work folder
    work: WorkDir
    seconds: dict


@pytest.fixture(scope="module")
def ref(tmp_path_factory) -> Reference:
    root = tmp_path_factory.mktemp("faults")
    scene = root / "scene"
    run(h2g("synth", scene, "--views", 8, "--size", "128x96"))
    config = root / "fault.yaml"
    config.write_text(CONFIG)
    out = OutDir(root / "out")
    work = WorkDir(out.root / "work")
    seconds = {}
    for stage, argv in stage_commands(scene, work.root, out.root, config).items():
        t0 = time.perf_counter()
        run(argv)
        seconds[stage] = time.perf_counter() - t0
    meta = json.loads(work.meta_file.read_text())
    seconds["colour"], seconds["grouping"] = meta["timings"]["colour_s"], meta["timings"]["grouping_s"]
    return Reference(root, scene, config, out, work, seconds)


def stage_commands(scene, work, out, config) -> dict:
    # in run's order: the colour stage, the supervision (which sees the fitted splats), the rest
    return {
        "colour": h2g("train", scene, "--work", work, "--config", config, "--stage", "colour"),
        "supervise": h2g("supervise", scene, "--work", work, "--config", config),
        "train": h2g("train", scene, "--work", work, "--config", config),
        "export": h2g("export", work, "--out", out, "--config", config),
        "render-levels": h2g("render-levels", out, "--config", config),
    }


def assert_npz_equal(a: Path, b: Path, skip: tuple[str, ...] = ()) -> None:
    x, y = read_npz(a), read_npz(b)
    assert sorted(x) == sorted(y), (a, b)
    for k in set(x) - set(skip):
        np.testing.assert_array_equal(x[k], y[k], err_msg=f"{a.name}: {k}")


def assert_same_export(a: OutDir, b: OutDir) -> None:
    from h2g_points.export.manifest import read_export_manifest

    ma, mb = read_export_manifest(a), read_export_manifest(b)
    assert ma["content_id"] == mb["content_id"] and ma["levels"] == mb["levels"]
    assert ma["fingerprint"] == mb["fingerprint"]
    names = sorted(p.name for p in a.export_dir.iterdir())
    assert names == sorted(p.name for p in b.export_dir.iterdir()) == sorted([*ma["files"], "manifest.json"])
    for name in names:
        pa, pb = a.export_dir / name, b.export_dir / name
        if name.endswith(".npz"):
            assert_npz_equal(pa, pb)
        elif name == "hierarchy.json":  # its timings differ
            da, db = (json.loads(p.read_text()) for p in (pa, pb))
            da.pop("seconds"), db.pop("seconds")
            assert da == db
        elif name != "manifest.json":
            assert pa.read_bytes() == pb.read_bytes(), name


def assert_same_renders(a: OutDir, b: OutDir) -> None:
    ma, mb = (json.loads(o.renders_manifest.read_text()) for o in (a, b))
    assert ma == mb
    for stem, files in ma["views"].items():
        for name in files:
            assert (a.renders_dir / stem / name).read_bytes() == (b.renders_dir / stem / name).read_bytes()
    assert sorted(p.name for p in a.renders_dir.iterdir()) == sorted([*ma["views"], "manifest.json"])


def copy_out(ref: Reference, dst: Path, renders: bool = False) -> OutDir:
    """The reference export (and renders) in another output folder, bound to the reference work."""
    o = OutDir(dst)
    shutil.copytree(ref.out.export_dir, o.export_dir)
    shutil.copyfile(ref.out.run_json, o.run_json)
    if renders:
        shutil.copytree(ref.out.renders_dir, o.renders_dir)
    return o


# ----------------------------------------------------------------------------------------------
# kill every stage at a random point, run it again


def test_killed_supervise_reruns_to_the_same_files(ref, tmp_path):
    w = WorkDir(tmp_path / "w")
    w.colour_dir.mkdir(parents=True)
    shutil.copyfile(ref.work.splats_file, w.splats_file)  # the supervision sees the fitted splats
    argv = stage_commands(ref.scene, w.root, None, ref.config)["supervise"]
    delay = RNG.uniform(0.3, 0.95) * ref.seconds["supervise"]
    killed = kill_after(argv, delay)
    run(argv)
    for p in sorted(ref.work.supervision_dir.glob("*.npz")):
        assert_npz_equal(w.supervision_dir / p.name, p, skip=("stats",))  # stats: timings
    assert leftovers(w.root) == [], f"killed={killed} at {delay:.2f} s"


def _killed_train(ref, tmp_path, stage: str) -> tuple[WorkDir, list[str], float]:
    """A work folder whose train run was killed at a random point of ``stage`` (colour: after its
    first checkpoint; grouping: after the colour stage wrote its splats)."""
    w = WorkDir(tmp_path / "w")
    shutil.copytree(ref.work.supervision_dir, w.supervision_dir)
    argv = stage_commands(ref.scene, w.root, None, ref.config)["train"]
    start = w.colour_checkpoint if stage == "colour" else w.splats_file
    delay = RNG.uniform(0.0, 0.8) * ref.seconds[stage]
    assert kill_when(argv, start, delay), f"train finished within {delay:.1f} s of {start.name}"
    return w, argv, delay


@pytest.mark.parametrize("stage", ["colour", "grouping"])
def test_killed_train_continues_to_the_same_result(ref, tmp_path, stage):
    from h2g_points.train.resume import read_npz_fingerprint

    w, argv, delay = _killed_train(ref, tmp_path, stage)
    colour_done = read_npz_fingerprint(w.splats_file)[0] == "ok"
    had = {
        "colour": w.colour_checkpoint.exists() and not colour_done,
        "grouping": w.grouping_checkpoint.exists(),
    }
    r = run(argv)
    where = f"killed {delay:.2f} s into the {stage} stage: {r.stderr}"
    if colour_done:
        assert (
            f"colour stage: finished earlier with the same settings and inputs, reusing {w.splats_file}"
            in r.stderr
        )
    for name, path in (("colour", w.colour_checkpoint), ("grouping", w.grouping_checkpoint)):
        if had[name]:  # one line says where it continues from
            assert f"{name} stage: continuing from {path} at iteration " in r.stderr, where
    assert_npz_equal(w.splats_file, ref.work.splats_file)
    assert_npz_equal(w.features_file, ref.work.features_file)
    assert leftovers(w.root) == [], where


def test_resume_refuses_changed_settings_and_a_plain_rerun_restarts(ref, tmp_path, capsys, monkeypatch):
    import h2g_points.train.colour as colour
    from h2g_points.cli import main

    w, argv, delay = _killed_train(ref, tmp_path, "colour")
    before = {p: p.read_bytes() for p in (w.meta_file, w.config_file) if p.exists()}
    changed = [*argv[3:], "--set", "scene.max_splats=500", "--set", "colour.densify=false"]
    capsys.readouterr()
    rc = main([*changed, "--resume"])
    line = one_error_line(capsys.readouterr().err)
    assert rc == 2 and "--resume" in line and "checkpoint.pt" in line
    assert "colour.densify true -> false" in line and "scene.max_splats 0 -> 500" in line
    assert {p: p.read_bytes() for p in before} == before  # nothing recorded for the refused run

    class Started(Exception):
        pass

    def started(*args, **kwargs):
        raise Started

    # without --resume the same change restarts the colour stage, saying why (stopped right there)
    monkeypatch.setattr(colour, "train_colour", started)
    with pytest.raises(Started):
        main(changed)
    err = capsys.readouterr().err
    assert (
        "colour stage: starting again at iteration 0, changed since" in err
        and "colour.densify true -> false" in err
    )


def test_killed_export_over_an_existing_one_leaves_either_whole(ref, tmp_path):
    from h2g_points.export.query import load_export

    two = OutDir(tmp_path / "two")  # the uninterrupted export with --levels 2
    run(h2g("export", ref.work.root, "--out", two.root, "--config", ref.config, "--levels", 2))
    o = copy_out(ref, tmp_path / "out")
    argv = h2g("export", ref.work.root, "--out", o.root, "--config", ref.config, "--levels", 2)
    delay = RNG.uniform(0.3, 0.95) * ref.seconds["export"]
    killed = kill_after(argv, delay)
    try:  # the old export or the new one, never a mix
        assert load_export(o).num_levels in (2, 3)
    except InputError as exc:  # killed in the instant between the swap and run.json: named
        assert "run.json: names export" in str(exc)
    run(argv)
    assert_same_export(o, two)
    assert not o.level_ply(2).exists() and leftovers(tmp_path) == [], f"killed={killed} at {delay:.2f} s"


def test_killed_render_levels_reruns_to_the_same_renders(ref, tmp_path):
    o = copy_out(ref, tmp_path / "out")
    argv = h2g("render-levels", o.root, "--config", ref.config)
    delay = RNG.uniform(0.3, 0.95) * ref.seconds["render-levels"]
    killed = kill_after(argv, delay)
    run(argv)
    assert_same_renders(o, ref.out)
    assert leftovers(o.root) == [], f"killed={killed} at {delay:.2f} s"


# ----------------------------------------------------------------------------------------------
# what later stages do when an earlier one changed


def test_render_levels_and_eval_refuse_an_export_of_other_splats(ref, tmp_path, capsys):
    from h2g_points.cli import main
    from h2g_points.splats import Splats

    w = WorkDir(tmp_path / "work")
    shutil.copytree(ref.work.root, w.root)
    o = copy_out(ref, tmp_path / "out")
    binding = json.loads(o.run_json.read_text())
    o.run_json.write_text(json.dumps({**binding, "work": str(w.root)}))
    s = Splats.load(w.splats_file)
    Splats(s.means * 1.01, s.quats, s.scales, s.opacities, s.colors).save(w.splats_file)  # retrained
    for argv in (
        ["render-levels", o.root],
        ["export", w.root, "--out", tmp_path / "out2"],
        ["eval", o.root, "--gt", ref.scene / "gt"],
    ):
        capsys.readouterr()
        rc = main([str(a) for a in argv])
        line = one_error_line(capsys.readouterr().err)
        assert rc == 2 and ("not the splats" in line or "trained on other splats" in line), line
    assert not (tmp_path / "out2").exists() and not o.metrics_json.exists() and not o.renders_dir.exists()


def test_run_resume_on_a_finished_output_reuses_everything(ref):
    files = [p for p in ref.out.root.rglob("*") if p.is_file()]
    stamp = {p: (p.stat().st_mtime_ns, p.read_bytes()) for p in files if "work" not in p.parts}
    r = run(h2g("run", ref.scene, "--out", ref.out.root, "--config", ref.config, "--resume"))
    for what in (
        "colour stage: finished earlier",
        "grouping stage: finished earlier",
        "export: ",
        "8 of 8 views",
    ):
        assert what in r.stderr, r.stderr
    assert {p: (p.stat().st_mtime_ns, p.read_bytes()) for p in stamp} == stamp
    assert leftovers(ref.root) == []
