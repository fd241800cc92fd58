"""One body's saved controllers set against each other on the validation commands, as
``experiments/select_controller.py`` runs it: the choice a group of seeds makes at its end
(:func:`remap_jax.runs.low_level_group.score_candidates`), for controllers from anywhere (the
exports of a run stopped before its selection, a new run's members beside the committed one)."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

from remap_jax.config import ConfigError
from remap_jax.low_level import CONTROLLER, controller_record, load_saved_controller
from remap_jax.runs.low_level_group import score_candidates, write_selection
from remap_jax.runs.runlog import device_name


def candidate_dirs(items: Sequence[str]) -> dict[str, str]:
    """``{name: folder}`` from ``NAME=DIR`` or ``DIR`` items (a ``DIR`` is named by its folder,
    by its parent's when it is a ``controller/`` folder); a name given twice is refused."""
    out: dict[str, str] = {}
    for item in items:
        name, sep, directory = item.partition("=")
        if not sep:
            p = Path(item)
            name, directory = (p.parent.name if p.name == CONTROLLER.folder else p.name), item
        if not name or not directory:
            raise ConfigError("candidates", item, "NAME=DIR or DIR")
        if name in out:
            raise ConfigError("candidates", item, f"distinct names (NAME=DIR): {name!r} is given twice")
        out[name] = directory
    return out


def select(candidates: dict[str, str], out: Path, seed: int = 0, steps: int = 400, episodes: int = 10) -> dict:
    """The candidate with the best validation score, copied to ``out`` (its run dir, or its
    ``controller/`` folder under ``out/controller``) with ``selection.json`` (every candidate's
    validation report, source folder and env steps) and ``test_commands.json``.  Bad input
    (fewer than one candidate, a folder without a controller, controllers of different bodies,
    an ``out`` that exists) is refused before anything is built or written."""
    if out.exists():
        raise ConfigError("out", str(out), "a new folder (nothing saved is overwritten)")
    for name, value in (("steps", steps), ("episodes", episodes)):
        if value <= 0:
            raise ConfigError(name, value, "an integer > 0")
    if not candidates:
        raise ConfigError("candidates", [], "one saved controller or more")
    records = {name: controller_record(d) for name, d in candidates.items()}  # a missing controller is refused here
    bodies = {name: rec["config"]["env"]["name"] for name, (_, rec) in records.items()}
    if len(set(bodies.values())) > 1:
        raise ConfigError("candidates", bodies, "controllers of one body")
    loaded = {name: load_saved_controller(directory, rec) for name, (directory, rec) in records.items()}
    best, reports, test = score_candidates(loaded, seed, steps, episodes)
    given, (directory, _) = Path(candidates[best]), records[best]
    into = CONTROLLER.folder if directory == given else ""  # a controller/ folder given itself
    hp = given / "hparams.json"
    hparams = {best: json.loads(hp.read_text())} if hp.exists() else {}
    extra = {"sources": {n: str(d) for n, (d, _) in records.items()}, "env_steps": {n: r.get("env_steps") for n, (_, r) in records.items()},
             "seed": seed, "device": device_name()}  # fmt: skip
    out.parent.mkdir(parents=True, exist_ok=True)
    write_selection(out, given, best, reports, test, hparams, into=into, extra=extra)
    for name, r in reports.items():
        print(f"{name:20s} validation score {r['score']:8.3f}  fall {r['fall_rate']:.2f}{'  <- kept' if name == best else ''}")
    print(f"kept {best}: test score {test['score']:.3f}, switching {test['switching']['score']:.3f} -> {out}")
    return {"kept": best, "validation_score": {n: r["score"] for n, r in reports.items()}, "test": test}
