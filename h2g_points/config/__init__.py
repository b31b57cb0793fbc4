"""Typed configuration, the ground floor of the package (it imports only ``errors``, ``utils``, yaml).

A :class:`Config` is a tree of dataclasses, one section per pipeline stage, each defined in its own
module here (:mod:`.scene`, :mod:`.supervision`, :mod:`.train` for ``colour``, ``grouping`` and
``loss``, :mod:`.export`, :mod:`.eval`); the stages import their section from here. Defaults are the
paper's values (appendix "Implementation details"); the preset ``default``
(``h2g_points/config/presets/default.yaml``) is their saved copy, and the other presets override a
few keys. Loading (:mod:`.loader`) is strict (:mod:`.fields`): an unknown key is an error naming its
dotted path, a value of the wrong type is an error naming the key, the expected type and the value
found, a choice outside a ``Literal[...]`` lists the choices.

    cfg = load_config("demo", overrides=["grouping.iterations=200"])   # a preset name or a YAML path
    cfg.grouping.iterations  # 200
"""

from h2g_points.config.eval import EvalConfig
from h2g_points.config.export import ExportConfig
from h2g_points.config.fields import check_choices, from_dict, to_dict
from h2g_points.config.loader import (
    PRESET_DIR,
    dump_config,
    load_config,
    preset_names,
    read_yaml,
    resolve_config_path,
    save_config,
)
from h2g_points.config.root import Config
from h2g_points.config.scene import SceneConfig
from h2g_points.config.supervision import SupervisionConfig
from h2g_points.config.train import ColourConfig, GroupingConfig, LossConfig
from h2g_points.utils.threads import apply_num_threads

CONFIG_DIR = PRESET_DIR  # the old name of the preset folder

__all__ = [
    "CONFIG_DIR",
    "PRESET_DIR",
    "ColourConfig",
    "Config",
    "EvalConfig",
    "ExportConfig",
    "GroupingConfig",
    "LossConfig",
    "SceneConfig",
    "SupervisionConfig",
    "apply_num_threads",
    "check_choices",
    "dump_config",
    "from_dict",
    "load_config",
    "preset_names",
    "read_yaml",
    "resolve_config_path",
    "save_config",
    "to_dict",
]
