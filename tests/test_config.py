import dataclasses
import subprocess
import sys
from pathlib import Path

import pytest

from h2g_points.config import PRESET_DIR, Config, dump_config, load_config, to_dict
from h2g_points.errors import InputError


def test_defaults_are_the_papers_values():
    cfg = load_config(PRESET_DIR / "default.yaml")
    g, loss = cfg.grouping, cfg.loss
    assert g.feature_dim == 256 and g.rays_per_iter == 8192
    assert g.iterations == 6000  # the paper's 20000: a departure measured in docs/METHOD.md section 3
    assert (g.lr, g.lr_final, g.warmup, g.weight_decay, g.grad_clip) == (1e-3, 1e-4, 1000, 1e-6, 1.0)
    assert loss.hierarchy_weight == 0.5 and loss.compact_weight == 1.0 and loss.root_weight == 2.0
    assert loss.lca_weight == 0.05 and loss.tau_lca == 0.5 and loss.tau_leaf == 0.22 and loss.tau_root == 0.20
    assert cfg.supervision.containment == 0.8
    assert g.curvature > 0 and loss.compact_margin > 0


def test_default_yaml_matches_dataclasses():
    # the file is the saved copy of the dataclass defaults, in both directions
    assert to_dict(load_config(PRESET_DIR / "default.yaml")) == to_dict(Config())
    repo = Path(__file__).resolve().parent.parent
    rc = subprocess.run([sys.executable, "-m", "tools.write_default_config", "--check"], cwd=repo)
    assert rc.returncode == 0


def test_presets_ship_inside_the_package_and_load_by_name(tmp_path, monkeypatch):
    import h2g_points

    assert PRESET_DIR.is_relative_to(Path(h2g_points.__file__).parent)
    assert {"default", "demo", "quick"} <= {p.stem for p in PRESET_DIR.glob("*.yaml")}
    monkeypatch.chdir(tmp_path)  # far from the checkout
    (tmp_path / "quick").mkdir()  # a folder named like a preset (an --out folder, say) is no config
    assert load_config("quick").grouping.iterations == 400
    with pytest.raises(InputError, match="nor a preset: bench_quality, default, demo, quick"):
        load_config("fast")


def test_config_import_stays_light():
    """``import h2g_points.config`` loads no torch, no tqdm and no stage code (only errors, utils, yaml)."""
    code = (
        "import sys, h2g_points.config as c; c.load_config('demo'); "
        "mods = [m for m in sys.modules if m.split('.')[0] in ('torch', 'tqdm') or m.startswith('h2g_points.')]; "
        "print(' '.join(sorted(mods)))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True
    ).stdout.split()
    assert not [m for m in out if m.split(".")[0] in ("torch", "tqdm")], out
    stages = ("scene", "supervision", "train", "export", "eval")
    assert not [m for m in out if m.split(".")[1] in stages], out
    assert "h2g_points.config" in out


def test_every_preset_loads():
    presets = sorted(PRESET_DIR.glob("*.yaml"))
    assert presets
    for p in presets:
        load_config(p)


def test_unknown_key_is_an_error_naming_it(tmp_path):
    f = tmp_path / "c.yaml"
    f.write_text("grouping:\n  iteratons: 10\n")
    with pytest.raises(InputError, match=r"grouping\.iteratons"):
        load_config(f)
    f.write_text("nonsense: 1\n")
    with pytest.raises(InputError, match="'nonsense'"):
        load_config(f)


def test_wrong_type_is_an_error_naming_key_and_value(tmp_path):
    f = tmp_path / "c.yaml"
    f.write_text("grouping:\n  iterations: many\n")
    with pytest.raises(InputError, match=r"grouping\.iterations.*integer.*many"):
        load_config(f)
    f.write_text("loss:\n  use_lca: 3\n")
    with pytest.raises(InputError, match=r"loss\.use_lca"):
        load_config(f)


def test_validation_rejects_bad_values():
    with pytest.raises(InputError, match="curvature"):
        load_config(overrides=["grouping.curvature=-1"])
    with pytest.raises(InputError, match="root_centroid"):
        load_config(overrides=["loss.root_centroid=leaves"])


def test_overrides_and_base(tmp_path):
    base = tmp_path / "a.yaml"
    base.write_text("grouping:\n  iterations: 50\n  lr: 1e-2\n")
    child = tmp_path / "b.yaml"
    child.write_text("base: a.yaml\ngrouping:\n  iterations: 60\n")
    cfg = load_config(child, overrides=["loss.tau_leaf=0.3", "seed=7"])
    assert cfg.grouping.iterations == 60 and cfg.grouping.lr == 1e-2
    assert cfg.loss.tau_leaf == 0.3 and cfg.seed == 7
    with pytest.raises(InputError, match="KEY=VALUE"):
        load_config(overrides=["grouping.iterations"])


def test_yaml_scientific_notation_strings_become_floats(tmp_path):
    f = tmp_path / "c.yaml"
    f.write_text("grouping:\n  lr: 1e-3\n")  # YAML 1.1 reads this as a string
    assert load_config(f).grouping.lr == 1e-3


def test_round_trip_through_dump(tmp_path):
    cfg = load_config(overrides=["grouping.iterations=123"])
    f = tmp_path / "r.yaml"
    f.write_text(dump_config(cfg))
    assert dataclasses.asdict(load_config(f)) == dataclasses.asdict(cfg)


def test_bad_yaml_names_the_file(tmp_path):
    f = tmp_path / "broken.yaml"
    f.write_text("grouping: [1, 2\n")
    with pytest.raises(InputError, match="broken.yaml"):
        load_config(f)
    with pytest.raises(InputError, match="no such file"):
        load_config(tmp_path / "missing.yaml")


def test_num_threads_applies_from_python_too():
    """The library entry points (train, export_work, evaluate, ...) honour num_threads, not only the CLI."""
    import torch

    from h2g_points.config import apply_num_threads
    from h2g_points.utils.threads import available_cores

    before = torch.get_num_threads()
    try:
        assert apply_num_threads(load_config(overrides=["num_threads=1"])) == 1
        assert torch.get_num_threads() == 1
        n = apply_num_threads(load_config())  # 0: from the cores other processes leave free
        assert 1 <= n <= available_cores() and torch.get_num_threads() == n
    finally:
        torch.set_num_threads(before)


def test_auto_threads_follow_the_free_cores(monkeypatch):
    """num_threads=0 takes as many threads as cores are free of other work, at least one; the governor
    re-checks on its interval and only when the count is automatic."""
    import torch

    from h2g_points.utils import threads

    monkeypatch.setattr(threads, "available_cores", lambda: 4)
    for free, want in ((4.0, 4), (3.4, 3), (0.7, 1), (0.0, 1), (6.0, 4)):
        monkeypatch.setattr(threads, "free_cores", lambda f=free: f)
        assert threads.auto_threads() == want
    before = torch.get_num_threads()
    try:
        monkeypatch.setattr(threads, "free_cores", lambda: 1.2)
        gov = threads.ThreadGovernor(load_config(), interval=0.0)
        torch.set_num_threads(2)
        gov.tick()
        assert torch.get_num_threads() == 1 and gov.changes == 1
        fixed = threads.ThreadGovernor(load_config(overrides=["num_threads=2"]), interval=0.0)
        torch.set_num_threads(2)
        fixed.tick()
        assert torch.get_num_threads() == 2 and fixed.changes == 0
    finally:
        torch.set_num_threads(before)


def test_free_cores_sees_a_busy_process():
    """A process spinning on one core is 'other work': the free cores drop by about one."""
    import subprocess
    import sys

    from h2g_points.utils import threads

    if threads._proc_stat_busy() is None:
        pytest.skip("no /proc/stat")
    threads.free_cores()  # opens the window
    spin = subprocess.Popen(
        [sys.executable, "-c", "import time\nt = time.time()\nwhile time.time() - t < 3: pass"]
    )
    try:
        import time

        time.sleep(0.5)
        threads.free_cores()  # the window starts with the spinner running
        time.sleep(1.5)
        free = threads.free_cores()
    finally:
        spin.kill()
        spin.wait()
    assert free <= threads.available_cores() - 0.8


def test_openmp_defaults_are_set_unless_the_user_chose():
    import os

    from h2g_points._openmp import OPENMP_DEFAULTS, set_openmp_defaults

    env = dict(os.environ)
    try:
        for key in (*OPENMP_DEFAULTS, "OMP_WAIT_POLICY"):
            os.environ.pop(key, None)
        set_openmp_defaults()
        assert all(os.environ[k] == v for k, v in OPENMP_DEFAULTS.items())
        os.environ.pop("GOMP_SPINCOUNT")
        os.environ["OMP_WAIT_POLICY"] = "ACTIVE"
        set_openmp_defaults()
        assert "GOMP_SPINCOUNT" not in os.environ
    finally:
        os.environ.clear()
        os.environ.update(env)


def test_choice_fields_list_their_choices_in_one_line():
    from h2g_points.config import ExportConfig

    with pytest.raises(
        InputError,
        match=r"^config key 'grouping.variant': expected one of 'hyperbolic', 'euclidean', got 'sphere'$",
    ):
        load_config(overrides=["grouping.variant=sphere"])
    with pytest.raises(
        InputError, match=r"'supervision.builtin_strategies\[1\]': expected one of 'boundary'"
    ):
        load_config(overrides=["supervision.builtin_strategies=[boundary, colour]"])
    with pytest.raises(
        InputError, match="'export.level_rule': expected one of 'supervision', 'eps', 'depth', got 'height'"
    ):
        ExportConfig(level_rule="height").validate()  # a section built in code is checked by validate()
