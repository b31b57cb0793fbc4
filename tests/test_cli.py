import subprocess
import sys

import pytest

from h2g_points import __version__
from h2g_points.cli import build_parser, main


def run_cli(*args, **kw):
    return subprocess.run([sys.executable, "-m", "h2g_points", *args], capture_output=True, text=True, **kw)


def test_help_and_version():
    r = run_cli("--help")
    assert r.returncode == 0 and "VERB" in r.stdout
    r = run_cli("--version")
    assert r.returncode == 0 and __version__ in r.stdout


def test_every_advertised_verb_has_help():
    parser = build_parser()
    verbs = parser._subparsers._group_actions[0].choices  # the registered subcommands
    for verb in (
        "sfm",
        "synth",
        "supervise",
        "train",
        "run",
        "export",
        "render-levels",
        "view",
        "eval",
        "demo",
    ):
        assert verb in verbs
    for verb in verbs:
        with pytest.raises(SystemExit) as e:
            main([verb, "--help"])
        assert e.value.code == 0


def test_bad_config_is_one_line_and_exit_2(tmp_path):
    cfg = tmp_path / "c.yaml"
    cfg.write_text("grouping:\n  bogus: 1\n")
    r = run_cli("supervise", str(tmp_path), "--work", str(tmp_path / "w"), "--config", str(cfg))
    assert r.returncode == 2
    assert "Traceback" not in r.stderr
    assert r.stderr.strip().count("\n") == 0 and "grouping.bogus" in r.stderr


def test_unknown_verb_exits_2():
    r = run_cli("frobnicate")
    assert r.returncode == 2 and "Traceback" not in r.stderr


@pytest.mark.slow
def test_skip_missing_from_the_cli(tmp_path):
    from h2g_points.scene.synth import make_synthetic_scene

    scene = tmp_path / "scene"
    make_synthetic_scene(scene, preset="tabletop", seed=1, views=4, size=(64, 48), oracle=False)
    missing = sorted((scene / "images").iterdir())[1]
    missing.unlink()
    args = ["supervise", str(scene), "--work", str(tmp_path / "w"), "--set", "supervision.workers=1"]
    r = run_cli(*args)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert missing.name in r.stderr and r.stderr.count("\n") == 1
    r = run_cli(*args, "--skip-missing")
    assert r.returncode == 0, r.stderr
    assert len(list((tmp_path / "w" / "supervision").glob("*.npz"))) == 3
