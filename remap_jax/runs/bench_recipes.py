"""Training recipes raced for the same wall time on each body, then scored on the test commands, as
``experiments/bench_recipes.py`` runs it."""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import jax
import matplotlib
import numpy as np

from remap_jax.cli import RunArgs
from remap_jax.config import low_level_preset
from remap_jax.hparams import SACHParams
from remap_jax.low_level import FINAL_STEPS, TEST_COMMANDS, evaluate_on_commands, make_low_level, make_low_level_eval
from remap_jax.report import BENCHMARKS, markdown_table, update_markdown_section, write_json
from remap_jax.runs.runlog import device_name

matplotlib.use("Agg")
import matplotlib.pyplot as plt

DOCS = BENCHMARKS


def train_for(cfg, seconds: float, evals: int, seed: int, eval_steps: int, eval_episodes: int) -> dict:
    """One recipe on one body for ``seconds`` of training wall time (from before the first
    compile); the test commands scored after each of ``evals`` equal stretches."""
    hp = SACHParams.default()
    prog = make_low_level(cfg)
    ev = make_low_level_eval(cfg, len(TEST_COMMANDS) * eval_episodes, eval_steps)
    t0, spent = time.perf_counter(), 0.0
    state = jax.block_until_ready(jax.jit(prog.init)(jax.random.PRNGKey(seed), hp))
    chunk = jax.jit(prog.run_chunk, static_argnums=2)
    curve, scores = [], []
    marks = [seconds * (i + 1) / evals for i in range(evals)]
    while marks:
        state, m = chunk(state, hp, cfg.chunk_steps)
        jax.block_until_ready(state)
        spent = time.perf_counter() - t0
        curve.append({"s": spent, "env_steps": int(state.env_steps), "grad_steps": int(state.agent.grad_steps),
                      "tracking_error": float(m["tracking_error"])})  # fmt: skip
        if spent >= marks[0]:
            marks.pop(0)
            t_ev = time.perf_counter()
            rep, _ = evaluate_on_commands(ev, state.agent, TEST_COMMANDS, eval_steps, eval_episodes, key=jax.random.PRNGKey(seed + 7))
            finals = [r[f"abs_error_last{FINAL_STEPS}"] for r in rep["commands"].values()]
            scores.append({"s": spent, "env_steps": int(state.env_steps), "final_error_mean": float(np.mean([f for f in finals if f is not None]))
                           if any(f is not None for f in finals) else None, "fall_rate": rep["fall_rate"], "score": rep["score"],
                           "commands": rep["commands"]})  # fmt: skip
            t0 += time.perf_counter() - t_ev  # the evaluation is not training time
    return {"curve": curve, "evals": scores}


def plot(agent: str, results: dict, out: Path) -> Path:
    fig, ax = plt.subplots(figsize=(7, 4))
    for recipe, r in results.items():
        c = r["curve"]
        (line,) = ax.plot([p["s"] for p in c], [p["tracking_error"] for p in c], label=f"{recipe}: training tracking error")
        ev = [e for e in r["evals"] if e["final_error_mean"] is not None]
        ax.plot([e["s"] for e in ev], [e["final_error_mean"] for e in ev], "o--", color=line.get_color(),
                label=f"{recipe}: test commands, last {FINAL_STEPS} steps")  # fmt: skip
    ax.set_xlabel("training seconds (compile included)")
    ax.set_ylabel("|Phi_u(s) - m|")
    ax.set_yscale("log")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(agent)
    fig.tight_layout()
    path = out / f"recipes_{agent}.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def table(rows: list[dict]) -> str:
    t = [{"body": r["agent"], "recipe": r["recipe"], "s": f"{r['seconds']:.0f}", "env steps": f"{r['env_steps']:,}",
          "grad updates": f"{r['grad_steps']:,}", "training tracking error": f"{r['tracking_error']:.3g}",
          "test commands, last 100 steps": "" if r["final_error_mean"] is None else f"{r['final_error_mean']:.3g}",
          "fall rate": f"{r['fall_rate']:.2f}"} for r in rows]  # fmt: skip
    r0 = rows[0]
    return (f"`experiments/bench_recipes.py` on {r0['device']}, seed {r0['seed']}: each recipe's controller trained alone for "
            f"{r0['seconds']:.0f} s of wall time (compile and prefill included), then scored on the test commands "
            f"(400 steps, mean |error| over the last {FINAL_STEPS}).\n\n" + markdown_table(t, list(t[0])))  # fmt: skip


def run(args: RunArgs, ns: argparse.Namespace) -> list[dict]:
    """The benchmark once its command line is read (``args``: the common flags, ``ns``: its own)."""
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    dev, rows = device_name(), []
    for agent in ns.agents:
        results = {}
        for recipe in ns.recipes:
            cfg = low_level_preset(recipe, agent)
            if ns.chunk_steps is not None:
                cfg = dataclasses.replace(cfg, chunk_steps=ns.chunk_steps)
            print(f"{agent} {recipe} on {dev} for {ns.seconds:.0f} s", flush=True)
            label = recipe if recipe not in results else f"{recipe} ({len(results) + 1})"
            results[label] = r = train_for(cfg, ns.seconds, ns.evals, args.seed, ns.eval_steps, ns.eval_episodes)
            last, ev = r["curve"][-1], r["evals"][-1]
            rows.append({"agent": agent, "recipe": recipe, "device": dev, "seed": args.seed, "seconds": last["s"], "env_steps": last["env_steps"],
                         "grad_steps": last["grad_steps"], "tracking_error": last["tracking_error"],
                         "final_error_mean": ev["final_error_mean"], "fall_rate": ev["fall_rate"], **r})  # fmt: skip
            write_json(out / "bench_recipes.json", rows)
            print({k: v for k, v in rows[-1].items() if k not in ("curve", "evals")}, flush=True)
        plot(agent, results, out)
    body = table(rows)
    print(body)
    if ns.docs:
        update_markdown_section(DOCS, f"bench_recipes {dev}", body, title="Benchmarks")
    return rows
