"""Which training stage starts at iteration 0, continues from its checkpoint, or is reused.

Each stage has a :class:`~h2g_points.utils.fingerprint.Fingerprint` of what its result depends on:

- colour: ``seed``, the ``scene`` section and the ``colour`` section (without ``checkpoint_every``
  and ``eval_every``, which change no result); inputs: the scene folder, its model files and its
  photos (names, sizes, times);
- grouping: ``seed``, the ``scene``, ``supervision`` (without ``workers``, ``preview``), ``grouping``
  (without ``checkpoint_every``) and ``loss`` sections; inputs: the splats (their content id) and
  the supervision files of the training views (their settings hashes).

The fingerprint is stored in the stage's checkpoints and in its output (``splats.npz``,
``features.npz``). :func:`plan_stage` compares it with the one of this run, in one of three modes:

- ``auto`` (the default of ``train`` and ``run``): an output with the same fingerprint is reused, a
  checkpoint with the same fingerprint is continued, anything else restarts the stage at iteration 0;
  each case is one log line naming the file and, for a restart, what changed;
- ``resume`` (``--resume``): the same, but a stored run with another fingerprint is an error;
- ``fresh`` (``--fresh``): the stage's checkpoint and output are removed and it starts over.

A restarted colour stage makes new splats, so the grouping stage after it sees a changed input and
restarts too.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from pathlib import Path

from h2g_points.errors import InputError
from h2g_points.utils.fingerprint import Fingerprint, flatten, scene_inputs
from h2g_points.utils.io import read_npz, settings_hash
from h2g_points.utils.log import note

MODES = ("auto", "resume", "fresh")
_NOT_RESULT_KEYS = {
    "colour": ("checkpoint_every", "eval_every"),
    "grouping": ("checkpoint_every",),
    "supervision": ("workers", "preview"),
}


def _section(d: dict, name: str) -> dict:
    return {k: v for k, v in d[name].items() if k not in _NOT_RESULT_KEYS.get(name, ())}


def colour_fingerprint(cfg, scene) -> Fingerprint:
    from h2g_points.config import to_dict

    d = to_dict(cfg)
    settings = flatten({"seed": d["seed"], "scene": d["scene"], "colour": _section(d, "colour")})
    return Fingerprint("colour", settings, scene_inputs(scene))


def supervision_inputs(work, scene) -> str:
    """The id of the training views' supervision files (their settings hashes; None where absent)."""
    from h2g_points.supervision.pipeline import cached_hash

    return settings_hash([[v.stem, cached_hash(work.supervision_file(v.stem))] for v in scene.train_views])


def grouping_settings(cfg) -> dict:
    from h2g_points.config import to_dict

    d = to_dict(cfg)
    return flatten(
        {
            "seed": d["seed"],
            "scene": d["scene"],
            "supervision": _section(d, "supervision"),
            "grouping": _section(d, "grouping"),
            "loss": d["loss"],
        }
    )


def grouping_fingerprint(cfg, scene, work, splats) -> Fingerprint:
    inputs = {"splats": splats.digest(), "supervision": supervision_inputs(work, scene)}
    return Fingerprint("grouping", grouping_settings(cfg), inputs)


def read_npz_fingerprint(path: Path) -> tuple[str, Fingerprint | None]:
    """(status, fingerprint) of a stage's output file: ``missing``, ``damaged`` (cannot be read),
    ``legacy`` (no fingerprint: an older version wrote it) or ``ok``."""
    if not path.exists():
        return "missing", None
    try:
        data = read_npz(path)  # every array: a truncated member fails here, not later
        fp = Fingerprint.from_dict(data["fingerprint"]) if "fingerprint" in data else None
    except Exception:  # zip, zlib and format errors of a damaged file
        return "damaged", None
    return ("ok", fp) if fp is not None else ("legacy", None)


@dataclass
class Plan:
    action: str  # 'reuse' (the output is current), 'resume' (continue the checkpoint) or 'start'
    state: dict | None = None  # the checkpoint to continue


def _remove(*paths: Path) -> None:
    for p in paths:
        with contextlib.suppress(FileNotFoundError):
            p.unlink()


def check_mode(mode: str) -> str:
    if mode not in MODES:
        raise InputError(f"resume mode: expected one of {', '.join(MODES)}, got {mode!r}")
    return mode


def plan_stage(stage: str, fp: Fingerprint, output: Path, checkpoint: Path, mode: str, total: int) -> Plan:
    """Decide how ``stage`` runs (see the module docstring); says so in one log line."""
    from h2g_points.train.checkpoint import load_checkpoint

    check_mode(mode)
    if mode == "fresh":
        _remove(checkpoint, output)
        return Plan("start")
    status, done = read_npz_fingerprint(output)
    if status == "ok" and fp.same(done):
        note(
            f"{stage} stage: finished earlier with the same settings and inputs, reusing {output} (--fresh redoes it)"
        )
        return Plan("reuse")
    if status == "damaged":
        note(f"{output}: damaged, it will be made again")
    state, state_fp = None, None
    if checkpoint.exists():
        try:
            state = load_checkpoint(checkpoint, stage)
        except InputError:
            if mode == "resume":
                raise
            note(f"{checkpoint}: damaged {stage} checkpoint, starting the {stage} stage at iteration 0")
        else:
            state_fp = Fingerprint.from_dict(state.get("fingerprint"))
    if state is not None and fp.same(state_fp):
        it = int(state.get("iteration", 0))
        note(f"{stage} stage: continuing from {checkpoint} at iteration {it} of {total}")
        return Plan("resume", state)
    if state is not None or status in ("ok", "legacy"):
        stored, old = (checkpoint, state_fp) if state is not None else (output, done)
        what = fp.changes(old)
        if mode == "resume":
            raise InputError(
                f"--resume: {stored} was made with other settings or inputs ({what}); "
                f"run without --resume to start the {stage} stage again with the new ones"
            )
        note(f"{stage} stage: starting again at iteration 0, changed since {stored}: {what}")
    _remove(checkpoint, output)
    return Plan("start")


def precheck_settings(stage: str, settings: dict, checkpoint: Path, output: Path) -> None:
    """Under ``--resume``: refuse before any work when the stored run of ``stage`` was made with other
    settings (its inputs can only be compared once the stages before it have run)."""
    stored = None
    if checkpoint.exists():
        try:
            import torch

            state = torch.load(checkpoint, map_location="cpu", weights_only=False)
            stored = Fingerprint.from_dict(state.get("fingerprint")), checkpoint
        except Exception:
            return  # plan_stage names a damaged checkpoint
    else:
        status, fp = read_npz_fingerprint(output)
        if status == "ok":
            stored = fp, output
    if stored is None or stored[0] is None:
        return
    now = Fingerprint(stage, settings, stored[0].inputs)
    if not now.same(stored[0]):
        raise InputError(
            f"--resume: {stored[1]} was made with other settings ({now.changes(stored[0])}); "
            f"run without --resume to start the {stage} stage again with the new ones"
        )
