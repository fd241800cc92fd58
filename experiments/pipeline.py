"""The main job: every stage of ReMAP on a preset, skipping stages already finished in ``--out``.

    python experiments/pipeline.py --preset cpu --out runs/pipeline [--agents halfcheetah ant]

Stages, in order (each writes ``OUT/<stage>/<env>/`` and a ``DONE.json`` when finished; a
second run skips what is done):

1. ``envs``: a batched random-action rollout of the simplified agent and of every agent's MJX
   body with the preset's batch and horizon: checks that each env compiles and steps, and
   records steps/s and the task reward of an untrained policy (a baseline for later stages).
2. ``meta`` (meta-knowledge acquisition), ``low_level`` (SMAI controllers) and ``deploy``
   (stride adaptation + evaluation) join as they are built; until then ``report.md`` lists them
   as not yet available.

The run ends with ``OUT/report.md``.
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import jax
import numpy as np
from rich.progress import Progress

import envs
from envs.wrappers import random_action_scan
from remap_jax.checkpoint import write_json
from remap_jax.cli import main_guard, parse
from remap_jax.config import BODIES, TASK_NAMES, PipelineConfig, get_preset
from remap_jax.runlog import RunDir, device_name, markdown_table

PENDING_STAGES = {
    "meta": "meta-knowledge acquisition (GRU VAE + DPMM + high-level SAC)",
    "low_level": "low-level SMAI controllers with the curriculum",
    "deploy": "stride adaptation and deployment evaluation (eval.json)",
}


def random_rollout(name: str, num_envs: int, steps: int, seed: int = 0) -> dict:
    """Random actions on the batched training stack of ``name``; per-task mean reward."""
    env = envs.make(name)
    stack = envs.wrap(env, num_envs)

    def record(s, s2):
        return s2.reward, s.info["task_id"], s2.done

    run = jax.jit(lambda key: random_action_scan(stack.step, stack.reset(key), key, (num_envs, env.action_size), steps, record)[1])
    t0 = time.perf_counter()
    jax.block_until_ready(run(jax.random.PRNGKey(seed)))
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    rew, tid, done = jax.block_until_ready(run(jax.random.PRNGKey(seed + 1)))
    wall = time.perf_counter() - t0
    rew, tid, done = np.asarray(rew), np.asarray(tid), np.asarray(done)
    per_task = {n: float(rew[tid == i].mean()) if np.any(tid == i) else None for i, n in enumerate(TASK_NAMES)}
    return {
        "env": name,
        "num_envs": num_envs,
        "steps": steps,
        "env_steps": int(num_envs * steps),
        "steps_per_s": num_envs * steps / wall,
        "compile_s": compile_s,
        "episodes_ended": int(done.sum()),
        "mean_reward": float(rew.mean()),
        "mean_reward_per_task": per_task,
        "finite": bool(np.all(np.isfinite(rew))),
    }


def stage_envs(cfg: PipelineConfig, out: Path, seed: int) -> list[dict]:
    names = ("simplified", *cfg.agents)
    rows = []
    with Progress() as progress:
        task = progress.add_task("envs stage", total=len(names))
        for name in names:
            d = out / "envs" / name
            done_file = d / "DONE.json"
            if done_file.exists():
                rows.append(json.loads(done_file.read_text()))
                progress.console.print(f"[dim]envs/{name}: done already, skipped")
            else:
                sac = cfg.meta.sac if name == "simplified" else cfg.low_level.sac
                steps = cfg.meta.env.horizon if name == "simplified" else cfg.low_level.env.horizon
                row = random_rollout(name, sac.num_envs, steps, seed)
                d.mkdir(parents=True, exist_ok=True)
                write_json(done_file, row)
                rows.append(row)
                progress.console.print(f"envs/{name}: {row['steps_per_s']:,.0f} steps/s, mean reward {row['mean_reward']:.3f}")
            progress.advance(task)
    return rows


def write_report(out: Path, cfg: PipelineConfig, env_rows: list[dict]) -> Path:
    lines = [
        f"# remap-jax pipeline report (preset `{cfg.preset}`)",
        "",
        f"Device: {device_name()}. Agents: {', '.join(cfg.agents)}.",
        "",
        "## Stage `envs`: random-action rollouts",
        "",
        markdown_table(env_rows, ["env", "num_envs", "steps", "env_steps", "steps_per_s", "compile_s", "episodes_ended", "mean_reward"]),
        "",
        "## Stages not yet available",
        "",
    ]
    lines += [f"- `{k}`: {v}" for k, v in PENDING_STAGES.items()]
    path = out / "report.md"
    path.write_text("\n".join(lines) + "\n")
    return path


def main(argv: Sequence[str] | None = None) -> Path:
    def add(p):
        p.add_argument("--agents", nargs="+", default=list(BODIES), choices=BODIES)

    run, cfg, _ = parse(argv, "pipeline.py", lambda ns: get_preset(ns.preset, tuple(ns.agents)), add)
    out = Path(run.out)
    # a finished stage is skipped, so rerunning the same command into the same folder is a resume
    rd = RunDir(out, cfg, resume=run.resume or (out / "config.json").exists(), tensorboard=False)
    t0 = time.perf_counter()
    rows = stage_envs(cfg, out, run.seed)
    rd.log(0, stage="envs", env_steps=sum(r["env_steps"] for r in rows), wall_s=time.perf_counter() - t0)
    rd.close()
    report = write_report(out, cfg, rows)
    print(f"report: {report}")
    return report


if __name__ == "__main__":
    main_guard(main)
    sys.exit(0)
