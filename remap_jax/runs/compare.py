"""Deployment results side by side, beside the paper's HalfCheetah rows, as
``experiments/compare.py`` writes them: the table per body, its record and the per-step figure."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

from envs.tasks import GOAL_IDS, VELOCITY_IDS
from remap_jax.config import TASK_NAMES, ConfigError, env_config
from remap_jax.paper import EVAL_METRICS, PAPER_HALFCHEETAH, PAPER_ROWS
from remap_jax.report import markdown_table, write_json

METRICS = tuple(PAPER_HALFCHEETAH)  # the numbers the paper reports
COLUMNS = ("", "method", *EVAL_METRICS, "protocol", "target_source", "seeds x episodes", "env_steps", "train_minutes", "device")
GOAL_TASKS = tuple(TASK_NAMES[i] for i in GOAL_IDS)
VELOCITY_TASKS = tuple(TASK_NAMES[i] for i in VELOCITY_IDS)


def read_eval(path: str | Path) -> dict:
    """The ``eval.json`` at ``path`` (a file, or a folder that holds one); a clear error names a
    missing or unreadable one."""
    p = Path(path)
    p = p / "eval.json" if p.is_dir() else p
    if not p.is_file():
        raise ConfigError("eval", str(path), "an eval.json of deploy_eval.py, or a folder that holds one")
    try:
        ev = json.loads(p.read_text())
    except ValueError as e:
        raise ConfigError("eval", str(p), f"a readable eval.json ({e})") from None
    missing = [k for k in ("agent", "per_task", *METRICS) if k not in ev]
    if missing:
        raise ConfigError("eval", str(p), f"an eval.json of deploy_eval.py (it lacks {missing})")
    return ev


def pooled_curve(ev: dict, tasks: Sequence[str]) -> np.ndarray:
    """The per-step squared error pooled over ``tasks`` (each has as many episodes, so the mean
    of their per-task curves), as ``goal_mse_*`` / ``vel_mse_*`` pool them."""
    return np.mean([ev["per_task"][t]["mse_per_step"] for t in tasks], axis=0)


def row(name: str, ev: dict) -> dict:
    """A table row of ``ev``: its scalars, protocol and size, and its total env steps."""
    steps = ev.get("env_steps", {})
    return {
        "": name,
        "method": ev.get("method", "remap"),
        **{k: ev[k] for k in EVAL_METRICS if k in ev},
        "protocol": ev.get("protocol", "paper_text"),
        "target_source": ev.get("target_source"),
        "seeds x episodes": f"{ev.get('seeds')} x {ev.get('episodes_per_task')}",
        "env_steps": int(sum(steps.values())) if isinstance(steps, dict) else None,
        "train_minutes": round(ev["train_wall_s"] / 60, 1)
        if "train_wall_s" in ev
        else None,  # a baseline's training (ReMAP: per stage, docs/results)
        "device": ev.get("device"),
    }


def record_seconds(ev: dict, dt: float) -> np.ndarray | None:
    """The simulated time (s) at each record of ``ev``: a baseline's records are
    ``record_every`` env steps apart, ReMAP's one stride (``mean_stride`` env steps on
    average); None when ``ev`` says neither."""
    every = ev.get("record_every", ev.get("mean_stride"))
    if not every:
        return None
    return (np.arange(ev["horizon"]) + 1) * float(every) * dt


def _task_panels(path: Path, draw, xlabel: str, title: str = "") -> None:
    """The goal and velocity tasks' panels of a per-step squared-error figure: ``draw(ax, tasks,
    kind)`` plots one panel (``kind``: ``"goal"`` or ``"vel"``), log scale, saved to ``path``."""
    fig, axes = plt.subplots(1, 2, figsize=(12, 3.8))
    for ax, tasks, kind in ((axes[0], GOAL_TASKS, "goal"), (axes[1], VELOCITY_TASKS, "vel")):
        draw(ax, tasks, kind)
        ax.set_yscale("log")
        ax.set_xlabel(xlabel)
        ax.set_title(f"{title}{'goal' if kind == 'goal' else 'velocity'} tasks")
    axes[0].set_ylabel("squared error")
    axes[1].legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def body_figure(rows: dict[str, dict], body: str, path: Path) -> None:
    """The goal and velocity tasks' per-step squared error of every row of one body against
    simulated seconds, the one time axis of ReMAP and the baselines (each on its own decision
    clock: a stride, or ``record_every`` env steps)."""
    import envs  # the body's seconds per env step (JAX and brax load here)

    dt = envs.make_from_config(env_config(body)).dt

    def draw(ax, tasks, kind):
        for name, ev in rows.items():
            curve = pooled_curve(ev, tasks)
            x = record_seconds(ev, dt)
            ax.plot(np.arange(1, len(curve) + 1) * dt if x is None else x, curve, label=f"{name} ({ev.get('method', 'remap')})")

    _task_panels(path, draw, "simulated time (s)", f"{body}: ")


def compare(rows: dict[str, dict], out: Path) -> dict:
    """``OUT/compare.md``, ``compare.json``, ``mse_per_step.png`` (every row against its
    records) and ``mse_per_step_<body>.png`` (each body's rows against simulated seconds) of the
    named eval records."""
    bodies = sorted({ev["agent"] for ev in rows.values()})
    paper = [
        {"": f"paper: {m} (HalfCheetah)", "method": m.lower(), **vals, "env_steps": vals.get("env_steps")} for m, vals in PAPER_ROWS.items()
    ]
    lines = ["# Deployment comparison", "", "Squared tracking error per high-level step; the paper's rows are its HalfCheetah numbers. "
             "env_steps: ours, the meta stage, this body's controller and its adaptation; the paper's, all four bodies (its cost figure).", ""]  # fmt: skip
    record: dict = {"paper": PAPER_ROWS, "bodies": {}}
    for body in bodies:
        mine = [row(n, ev) for n, ev in rows.items() if ev["agent"] == body]
        record["bodies"][body] = mine
        lines += [f"## {body}", "", markdown_table([*paper, *mine], list(COLUMNS)), ""]
    for body in bodies:
        body_figure({n: ev for n, ev in rows.items() if ev["agent"] == body}, body, out / f"mse_per_step_{body}.png")
    remap = PAPER_ROWS["ReMAP"]

    def draw(ax, tasks, kind):
        for name, ev in rows.items():
            ax.plot(pooled_curve(ev, tasks), label=name)
        ax.axhline(remap[f"{kind}_mse_mean"], ls="--", color="k", lw=1, label="paper: ReMAP mean")
        last = len(pooled_curve(next(iter(rows.values())), tasks)) - 1
        ax.plot([last], [remap[f"{kind}_mse_final"]], "k*", label="paper: ReMAP final")

    _task_panels(out / "mse_per_step.png", draw, "high-level step")
    (out / "compare.md").write_text("\n".join(lines))
    write_json(out / "compare.json", record)
    return record
