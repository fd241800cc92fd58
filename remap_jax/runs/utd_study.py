"""The update-to-data study, as ``experiments/utd_study.py`` runs it: one low-level training
run per (updates per vectorized step, batch) setting and seed, each read back once finished, the
table at equal env-step windows and, with ``--docs``, its page of ``docs/results/``."""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import numpy as np

from remap_jax.config import TASK_NAMES, ConfigError, LowLevelConfig
from remap_jax.errors import DivergedError
from remap_jax.report import markdown_table, read_metrics, results_page, update_markdown_section, write_json
from remap_jax.runs import low_level_train as low_run

WINDOWS = 3


def windows(rows: list[dict], key: str, total: int) -> list[float | None]:
    """Mean of ``key`` over the logged rows in each of :data:`WINDOWS` equal env-step windows."""
    e = np.array([r["env_steps"] for r in rows])
    v = np.array([r[key] for r in rows], dtype=float)
    edges = np.linspace(0, total, WINDOWS + 1)
    out = []
    for lo, hi in itertools.pairwise(edges):
        m = (e > lo) & (e <= hi) & np.isfinite(v)
        out.append(float(v[m].mean()) if m.any() else None)
    return out


def summarize(run_dir: Path, updates: int, batch: int, seed: int, num_envs: int) -> dict:
    """One row of the table from a finished run directory."""
    rows = read_metrics(run_dir / "metrics.jsonl")
    if not rows:
        raise ConfigError("out", str(run_dir), "a run directory with metrics.jsonl")
    ev = json.loads((run_dir / "eval_commands.json").read_text())
    total = int(rows[-1]["env_steps"])
    device = json.loads((run_dir / "config.json").read_text())["device"]
    return {
        "device": f"{device['device_kind']} ({device['platform']})",
        "platform": device["platform"],
        "updates": updates,
        "batch": batch,
        "seed": seed,
        "utd": updates / num_envs,
        "samples_per_env_step": updates * batch / num_envs,
        "env_steps": total,
        "grad_steps": int(rows[-1]["grad_steps"]),
        "wall_s": float(rows[-1]["wall_s"]),
        "tracking_error": windows(rows, "tracking_error", total),
        "reward": windows(rows, "reward", total),
        "fixed_abs_error": ev["fixed_commands"]["abs_error_mean"],
        "finished": bool(ev.get("finished")),
    }


def _mean(values: list) -> float | None:
    v = [x for x in values if x is not None]
    return float(np.mean(v)) if v else None


def write_docs(rows: list[dict], cfg: LowLevelConfig, preset: str) -> str:
    """The markdown table: one row per run, then the mean over seeds per setting."""
    settings = sorted({(r["updates"], r["batch"]) for r in rows}, key=lambda s: (s[0] * s[1], s[1]))

    def line(label: str, rs: list[dict]) -> dict:
        out = {"setting": label, "UTD": f"1/{round(1 / rs[0]['utd'])}" if rs[0]["utd"] < 1 else f"{rs[0]['utd']:g}",
               "batch": rs[0]["batch"], "samples/env step": rs[0]["samples_per_env_step"],
               "grad updates": _mean([r["grad_steps"] for r in rs]), "wall s": _mean([r["wall_s"] for r in rs])}  # fmt: skip
        for w in range(WINDOWS):
            out[f"tracking err, window {w + 1}"] = _mean([r["tracking_error"][w] for r in rs])
        out[f"reward, window {WINDOWS}"] = _mean([r["reward"][-1] for r in rs])
        for n in TASK_NAMES:
            out[f"fixed {n}"] = _mean([r["fixed_abs_error"][n] for r in rs])
        return out

    table = []
    for u, b in settings:
        group = [r for r in rows if (r["updates"], r["batch"]) == (u, b)]
        rs = [r for r in group if "diverged" not in r]
        table += [line(f"{u}:{b} seed {r['seed']}", [r]) for r in rs]
        table += [{"setting": f"{u}:{b} seed {r['seed']}: diverged"} for r in group if "diverged" in r]
        if rs:
            table.append(line(f"**{u}:{b} mean of {len(rs)}**", rs))
    ran = [r for r in rows if "diverged" not in r]
    steps = max((r["env_steps"] for r in ran), default=0)
    device = ", ".join(sorted({r["device"] for r in ran}))
    body = (
        f"`experiments/utd_study.py --agent {cfg.env.name} --preset {preset}` on {device}: {cfg.sac.num_envs} envs, "
        f"networks {cfg.sac.hidden}, {cfg.epochs} epochs (about {steps:,} env steps) per run. Setting `U:B` = gradient "
        f"updates per vectorized step : batch size. Tracking error (training, mean absolute over the curriculum's commands) "
        f"in {WINDOWS} equal windows of env steps; fixed commands: mean absolute error over "
        f"{min(cfg.env.horizon, 400)} steps (goal +-3 m, velocity +-2 m/s).\n\n"
    )
    return body + markdown_table(table, list(next(t for t in table if len(t) > 1)) if ran else ["setting"])


def study(configs: dict[tuple[int, int], LowLevelConfig], seeds: list[int], out: Path, max_wall_s: float | None,
          preset: str, docs: bool = False) -> list[dict]:  # fmt: skip
    """Train (or read back) each ``(updates, batch)`` setting's config for every seed into
    ``out/u{U}_b{B}_s{seed}``; a diverged run is listed as such and the others go on.  Writes
    ``out/utd_study.json`` after every run and, with ``docs``, the table (:func:`write_docs`)."""
    rows = []
    for (u, b), cfg in configs.items():
        for seed in seeds:
            d = out / f"u{u}_b{b}_s{seed}"
            done = (d / "eval_commands.json").exists() and json.loads((d / "eval_commands.json").read_text()).get("finished")
            try:
                if not done:
                    low_run.train(cfg, d, seed, resume=(d / "config.json").exists(), max_wall_s=max_wall_s)
                rows.append(summarize(d, u, b, seed, cfg.sac.num_envs))
            except DivergedError as e:  # recorded; the other runs go on
                rows.append({"updates": u, "batch": b, "seed": seed, "diverged": str(e)})
            print(json.dumps(rows[-1]), flush=True)
            write_json(out / "utd_study.json", rows)
    if docs:
        base = next(iter(configs.values()))
        body = write_docs(rows, base, preset)
        platforms = "_".join(sorted({r["platform"] for r in rows if "platform" in r})) or "none"
        title = f"Update-to-data study, {base.env.name}, {platforms}"
        update_markdown_section(results_page(f"update-to-data-study-{base.env.name}-{platforms}"), f"utd_study_{base.env.name}_{platforms}",
                                body, title=title)  # fmt: skip
        print(body)
    return rows
