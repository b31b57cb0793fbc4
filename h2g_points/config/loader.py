"""Config files: the presets shipped in the package, ``base:`` inheritance, ``--set`` overrides.

cfg = load_config("demo", overrides=["grouping.iterations=200"])   # a preset name or a YAML path
cfg.grouping.iterations  # 200
"""

from __future__ import annotations

import os
from importlib import resources
from pathlib import Path

import yaml

from h2g_points.config.fields import from_dict, to_dict
from h2g_points.config.root import Config
from h2g_points.errors import InputError

PRESET_DIR = Path(os.fspath(resources.files("h2g_points.config") / "presets"))
"""The presets shipped inside the package (``default``, ``demo``, ``quick``, ``bench_quality``)."""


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
    except UnicodeDecodeError as exc:
        raise InputError(
            f"{path}: expected a UTF-8 text file (YAML), found a byte that is not UTF-8 at offset {exc.start}"
        ) from None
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
