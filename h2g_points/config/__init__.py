"""Typed configuration.

A :class:`Config` is a tree of dataclasses, one section per pipeline stage; each section is defined
next to the code that reads it (``h2g_points/<stage>/config.py``). Defaults are the paper's values
(appendix "Implementation details"); ``configs/default.yaml`` is their saved copy, and other presets
in ``configs/`` override a few keys. Loading is strict: an unknown key is an error naming its dotted
path, a value of the wrong type is an error naming the key, the expected type and the value found.

    cfg = load_config("configs/demo.yaml", overrides=["grouping.iterations=200"])
    cfg.grouping.iterations  # 200
"""

from __future__ import annotations

import dataclasses
import os
import types
import typing
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Literal, Union, get_args, get_origin

import yaml

from h2g_points.errors import InputError
from h2g_points.eval.config import EvalConfig
from h2g_points.export.config import ExportConfig
from h2g_points.scene.config import SceneConfig
from h2g_points.supervision.config import SupervisionConfig
from h2g_points.train.config import ColourConfig, GroupingConfig, LossConfig

PRESET_DIR = Path(os.fspath(resources.files(__name__) / "presets"))
"""The presets shipped inside the package (``default``, ``demo``, ``quick``, ``bench_quality``)."""
CONFIG_DIR = PRESET_DIR  # the old name


@dataclass
class Config:
    """The whole pipeline's settings."""

    seed: int = 0
    """Seed of every random choice (ray sampling, initialisation, damage of oracle proposals)."""
    num_threads: int = 0
    """Threads for torch and the C++ core; 0 keeps the library defaults (all cores)."""
    scene: SceneConfig = field(default_factory=SceneConfig)
    supervision: SupervisionConfig = field(default_factory=SupervisionConfig)
    colour: ColourConfig = field(default_factory=ColourConfig)
    grouping: GroupingConfig = field(default_factory=GroupingConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    export: ExportConfig = field(default_factory=ExportConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)


# ----------------------------------------------------------------------------------------------
# strict conversion from plain data to dataclasses


def _type_name(tp: Any) -> str:
    if get_origin(tp) is Literal:
        return " | ".join(repr(a) for a in get_args(tp))
    return getattr(tp, "__name__", None) or str(tp).replace("typing.", "")


def _convert(value: Any, tp: Any, key: str) -> Any:
    origin = get_origin(tp)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise InputError(
                f"config key '{key}': expected a mapping for section {tp.__name__}, got {value!r}"
            )
        return from_dict(tp, value, prefix=key + ".")
    if origin is Literal:
        choices = get_args(tp)
        if value not in choices:
            raise InputError(
                f"config key '{key}': expected one of {', '.join(repr(c) for c in choices)}, got {value!r}"
            )
        return value
    if origin in (Union, types.UnionType):
        args = get_args(tp)
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _convert(value, arg, key)
            except InputError as exc:
                errors.append(str(exc))
        raise InputError(f"config key '{key}': expected {_type_name(tp)}, got {value!r}")
    if origin in (list, tuple):
        if not isinstance(value, (list, tuple)):
            raise InputError(f"config key '{key}': expected a list, got {value!r}")
        args = get_args(tp)
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(args) != len(value):
                raise InputError(
                    f"config key '{key}': expected {len(args)} items, got {len(value)}: {value!r}"
                )
            return tuple(_convert(v, a, f"{key}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
        item = args[0] if args else Any
        out = [_convert(v, item, f"{key}[{i}]") for i, v in enumerate(value)]
        return tuple(out) if origin is tuple else out
    if origin is dict:
        if not isinstance(value, dict):
            raise InputError(f"config key '{key}': expected a mapping, got {value!r}")
        return dict(value)
    if tp is Any:
        return value
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise InputError(f"config key '{key}': expected true or false, got {value!r}")
    if tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        raise InputError(f"config key '{key}': expected an integer, got {value!r}")
    if tp is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        if isinstance(value, str):  # YAML 1.1 reads "1e-3" as a string
            try:
                return float(value)
            except ValueError:
                pass
        raise InputError(f"config key '{key}': expected a number, got {value!r}")
    if tp is str:
        if isinstance(value, str):
            return value
        raise InputError(f"config key '{key}': expected a string, got {value!r}")
    raise TypeError(f"config key '{key}': unsupported field type {tp!r}")  # a bug, not bad input


def from_dict(cls: type, data: dict, prefix: str = ""):
    """Build dataclass ``cls`` from ``data``; unknown keys and wrong types raise :class:`InputError`."""
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    for key in data:
        if key not in names:
            close = [n for n in names if n.startswith(str(key)[:3])]
            hint = f" (did you mean {', '.join(sorted(close))}?)" if close else ""
            raise InputError(f"unknown config key '{prefix}{key}'{hint}")
    kwargs = {name: _convert(value, hints[name], prefix + name) for name, value in data.items()}
    obj = cls(**kwargs)
    validate = getattr(obj, "validate", None)
    if callable(validate):
        validate()
    return obj


def to_dict(cfg: Any) -> dict:
    """Plain-data copy of a config (tuples become lists so that YAML stays simple)."""

    def plain(v):
        if dataclasses.is_dataclass(v):
            return {f.name: plain(getattr(v, f.name)) for f in dataclasses.fields(v)}
        if isinstance(v, (list, tuple)):
            return [plain(x) for x in v]
        if isinstance(v, dict):
            return {k: plain(x) for k, x in v.items()}
        return v

    return plain(cfg)


def _merge(base: dict, update: dict) -> dict:
    out = dict(base)
    for k, v in update.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _merge(out[k], v)
        else:
            out[k] = v
    return out


def _parse_override(item: str) -> dict:
    if "=" not in item:
        raise InputError(
            f"--set {item!r}: expected KEY=VALUE with a dotted key, e.g. grouping.iterations=500"
        )
    key, raw = item.split("=", 1)
    key = key.strip()
    if not key:
        raise InputError(f"--set {item!r}: empty key")
    value = yaml.safe_load(raw) if raw.strip() else ""
    out: dict = {}
    node = out
    parts = key.split(".")
    for p in parts[:-1]:
        node = node.setdefault(p, {})
    node[parts[-1]] = value
    return out


def resolve_config_path(path: str | os.PathLike) -> Path:
    """A config path as given, or the name of a preset shipped in the package (``demo`` ->
    ``h2g_points/config/presets/demo.yaml``)."""
    p = Path(path)
    if p.is_file():
        return p
    for cand in (PRESET_DIR / p, PRESET_DIR / f"{p}.yaml"):
        if cand.is_file():
            return cand
    names = ", ".join(preset_names())
    raise InputError(f"--config {path}: no such file (nor a preset: {names})")


def preset_names() -> list[str]:
    """The names of the shipped presets (``--config NAME``)."""
    return sorted(p.stem for p in PRESET_DIR.glob("*.yaml"))


def read_yaml(path: Path) -> dict:
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}" if mark is not None else ""
        raise InputError(f"{path}: not valid YAML{where}: {getattr(exc, 'problem', exc)}") from None
    except OSError as exc:
        raise InputError(f"{path}: cannot read config: {exc.strerror}") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise InputError(f"{path}: expected a mapping of config sections, got {type(data).__name__}")
    return data


def load_config(path: str | os.PathLike | None = None, overrides: list[str] | None = None) -> Config:
    """Load a config file (partial files are fine: missing keys keep their defaults).

    A file may start with ``base: OTHER.yaml`` (relative to itself, or a preset name) to inherit.
    ``overrides`` are ``dotted.key=value`` strings applied last (the CLI's ``--set``).
    """
    data: dict = {}
    if path is not None:
        data = _load_with_base(resolve_config_path(path), seen=set())
    for item in overrides or []:
        data = _merge(data, _parse_override(item))
    return from_dict(Config, data)


def _load_with_base(path: Path, seen: set) -> dict:
    path = path.resolve()
    if path in seen:
        raise InputError(f"{path}: 'base' chain loops back to itself")
    seen.add(path)
    data = read_yaml(path)
    base = data.pop("base", None)
    if base is None:
        return data
    if not isinstance(base, str):
        raise InputError(f"{path}: 'base' must be a file name, got {base!r}")
    base_path = path.parent / base
    if not base_path.exists():
        base_path = resolve_config_path(base)
    return _merge(_load_with_base(base_path, seen), data)


def dump_config(cfg: Config) -> str:
    return yaml.safe_dump(to_dict(cfg), sort_keys=False, default_flow_style=None, width=100)


def save_config(cfg: Config, path: str | os.PathLike) -> Path:
    from h2g_points.utils.io import atomic_write_text

    return atomic_write_text(path, dump_config(cfg))


def apply_num_threads(cfg) -> None:
    """Set torch's (and so the C++ cores') thread count from ``cfg.num_threads`` when it is > 0.

    Every pipeline entry point calls this (the CLI verbs and the library functions they run), so that
    ``num_threads`` holds whether the pipeline is driven from the command line or from Python.
    """
    n = int(getattr(cfg, "num_threads", 0) or 0)
    if n > 0:
        import torch

        if torch.get_num_threads() != n:
            torch.set_num_threads(n)
