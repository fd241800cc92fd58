"""The main job, as ``experiments/pipeline.py`` runs it: every stage of ReMAP on a preset (the
envs' random-action rollouts, meta-knowledge, each body's controller, alone or as one group, and
each body's deployment), a stage skipped once its ``DONE.json`` is written, ``--max-wall-s``
shared among the stages, the plan printed first and ``report.md`` at the end."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import NamedTuple

import jax
import numpy as np
from rich.console import Console
from rich.progress import Progress

import envs
from envs.wrappers import random_action_scan
from remap_jax.config import (
    PAPER_ENV_STEPS,
    TARGET_SOURCES,
    TASK_NAMES,
    LowLevelGroupConfig,
    PipelineConfig,
    pipeline_low_level,
)
from remap_jax.low_level import CONTROLLER, controller_record
from remap_jax.meta import MODULE, module_record
from remap_jax.paper import EVAL_METRICS, PAPER_HALFCHEETAH
from remap_jax.report import markdown_table, write_json
from remap_jax.runs import deploy_eval as deploy_run
from remap_jax.runs import low_level_group as group_run
from remap_jax.runs import low_level_train as low_run
from remap_jax.runs import meta_train as meta_run
from remap_jax.runs.runlog import RunDir, device_name

CHECKPOINTS = Path(__file__).resolve().parents[2] / "checkpoints"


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


def _stage(out: Path, name: str, fn, console, describe=None) -> dict:
    """Run ``fn() -> dict`` unless ``out/name/DONE.json`` exists; the record gets the wall time.
    A record with ``finished: false`` (a training stage stopped by ``--max-wall-s``) writes no
    ``DONE.json``, so the next run continues that stage from its checkpoints.
    ``describe(rec) -> str`` adds to the one line printed when it finishes."""
    done = out / name / "DONE.json"
    if done.exists():
        console.print(f"[dim]{name}: done already, skipped")
        return json.loads(done.read_text())
    t0 = time.perf_counter()
    rec = {**fn(), "wall_s": time.perf_counter() - t0}
    if not rec.get("finished", True):
        console.print(f"{name}: stopped unfinished after {rec['wall_s']:.0f} s (--max-wall-s); rerun the command to continue it")
        return rec
    write_json(done, rec)
    console.print(f"{name}: done in {rec['wall_s']:.0f} s" + (f"; {describe(rec)}" if describe else ""))
    return rec


class Clock:
    """The pipeline's ``--max-wall-s``: what is left of it for the next stage (``None``: no limit)."""

    def __init__(self, max_wall_s: float | None):
        self.deadline = None if max_wall_s is None else time.perf_counter() + max_wall_s

    def left(self) -> float | None:
        return None if self.deadline is None else max(self.deadline - time.perf_counter(), 0.0)

    def out(self) -> bool:
        return self.deadline is not None and time.perf_counter() >= self.deadline


def _resuming(run_dir: Path) -> bool:
    """A training stage's run folder that already holds a run (an earlier, stopped or killed
    pipeline run) is continued from its newest checkpoint."""
    return (run_dir / "config.json").exists()


def stage_envs(cfg: PipelineConfig, out: Path, seed: int) -> list[dict]:
    names = ("simplified", *cfg.agents)
    rows = []
    with Progress() as progress:
        task = progress.add_task("envs stage", total=len(names))
        for name in names:

            def roll(name=name) -> dict:
                sac = cfg.meta.sac if name == "simplified" else cfg.low_level.sac
                steps = cfg.meta.env.horizon if name == "simplified" else cfg.low_level.env.horizon
                return random_rollout(name, sac.num_envs, steps, seed)

            def describe(row) -> str:
                return f"{row['steps_per_s']:,.0f} steps/s, mean reward {row['mean_reward']:.3f}"

            rows.append(_stage(out, f"envs/{name}", roll, progress.console, describe))
            progress.advance(task)
    return rows


class Sources(NamedTuple):
    """Where the pipeline's modules come from: a trained module's folder, or ``None`` (trained
    by the pipeline)."""

    meta: str | None
    low: dict[str, str | None]


def module_sources(cfg: PipelineConfig, train: str, meta_dir: str | None, low_dirs: dict[str, str]) -> Sources:
    """``--meta``/``--low`` where given, else with ``--train auto`` the committed module in
    ``checkpoints/`` where there is one, else ``None`` (the pipeline trains it)."""
    meta = meta_dir or (str(CHECKPOINTS / "meta") if train == "auto" and (CHECKPOINTS / "meta" / MODULE.folder).exists() else None)
    low = {
        a: low_dirs.get(a) or (str(CHECKPOINTS / a) if train == "auto" and (CHECKPOINTS / a / CONTROLLER.folder).exists() else None)
        for a in cfg.agents
    }
    return Sources(meta, low)


# seconds per stage on the 2-core CPU with the `cpu` preset (measured;
# docs/results/): the start-of-run estimate of the main command
CPU_SECONDS = {"envs_body": 25, "envs_simplified": 3, "meta": 1100, "low_level": 250, "deploy_quick": 185, "deploy_study": 480}


def plan(cfg: PipelineConfig, sources: Sources, study: bool, out: Path) -> list[str]:
    """What the run will do, stage by stage, and (for the `cpu` preset on a CPU) about how
    long; stages already done in ``out`` are skipped and counted as such."""

    def done(name: str) -> bool:
        return (out / name / "DONE.json").exists()

    lines, total = [], 0.0
    rows = [("envs/simplified", "a random-action rollout", CPU_SECONDS["envs_simplified"])]
    rows += [(f"envs/{a}", "a random-action rollout", CPU_SECONDS["envs_body"]) for a in cfg.agents]
    rows.append(
        ("meta", f"use {sources.meta}" if sources.meta else f"train ({cfg.meta.epochs} epochs)", 0 if sources.meta else CPU_SECONDS["meta"])
    )
    for a in cfg.agents:
        src = sources.low[a]
        rows.append((f"low_level/{a}", f"use {src}" if src else "train", 0 if src else CPU_SECONDS["low_level"]))
    d = cfg.deploy
    for a in cfg.agents:
        what = f"{d.seeds} seeds x {d.episodes_per_task} episodes per task, after {d.adaptation_episodes} adaptation episodes per task"
        rows.append((f"deploy/{a}", what, CPU_SECONDS["deploy_study" if study else "deploy_quick"]))
    for name, what, secs in rows:
        skip = done(name)
        total += 0 if skip else secs
        lines.append(f"  {name}: {'done already, skipped' if skip else what}")
    if cfg.preset == "cpu" and jax.default_backend() == "cpu":
        lines.append(f"about {total / 60:.0f} minutes on a 2-core CPU")
    return lines


class Stages(NamedTuple):
    """The stage records so far, and the stage that ran out of ``--max-wall-s`` (``None``: all ran)."""

    records: dict
    stopped: str | None


def run_stages(
    cfg: PipelineConfig,
    out: Path,
    seed: int,
    sources: Sources,
    console,
    clock: Clock | None = None,
) -> Stages:
    """Every stage after ``envs``, each module from ``sources`` or trained; stops after a stage
    that ran out of ``clock``."""
    clock = clock or Clock(None)
    stages: dict = {}

    def run(name: str, fn) -> bool:
        """Run stage ``name`` if time is left; whether the pipeline goes on after it."""
        if clock.out() and not (out / name / "DONE.json").exists():
            return False
        stages[name] = _stage(out, name, fn, console)
        return stages[name].get("finished", True)

    def meta():
        if sources.meta:
            info = module_record(sources.meta)[1]
            return {"source": sources.meta, "trained": False, "env_steps": int(info.get("env_steps", 0))}
        run_dir = out / "meta" / "run"
        res = meta_run.train(cfg.meta, run_dir, seed, resume=_resuming(run_dir), max_wall_s=clock.left())
        return {"source": str(run_dir), "trained": True, **res}

    if not run("meta", meta):
        return Stages(stages, "meta")
    grouped = [a for a in cfg.agents if sources.low[a] is None] if cfg.low_level_group else []
    group_dir = out / "low_level" / "group" / "run"
    if grouped:

        def group():
            group_cfg = LowLevelGroupConfig(tuple(pipeline_low_level(cfg, a) for a in grouped))
            res = group_run.train(group_cfg, group_dir, seed, resume=_resuming(group_dir), max_wall_s=clock.left())
            return {"source": str(group_dir), "trained": True, "agents": grouped, **res}

        if not run("low_level/group", group):
            return Stages(stages, "low_level/group")

    for agent in cfg.agents:

        def low(agent=agent):
            if sources.low[agent]:
                info = controller_record(sources.low[agent])[1]
                return {"source": sources.low[agent], "trained": False, "env_steps": int(info.get("env_steps", 0))}
            if agent in grouped:
                body = stages["low_level/group"]["bodies"][agent]
                return {"source": str(group_dir / agent), "trained": True, "in_group": True, **body}
            run_dir = out / "low_level" / agent / "run"
            res = low_run.train(pipeline_low_level(cfg, agent), run_dir, seed, resume=_resuming(run_dir), max_wall_s=clock.left())
            return {"source": str(run_dir), "trained": True, **res}

        if not run(f"low_level/{agent}", low):
            return Stages(stages, f"low_level/{agent}")

        def dep(agent=agent):
            res = deploy_run.deploy(cfg.deploy, agent, stages["meta"]["source"], stages[f"low_level/{agent}"]["source"],
                                     out / "deploy", seed=seed, resume=_resuming(out / "deploy" / agent))  # fmt: skip
            return {
                "eval": {m: f"deploy/{agent}/{m}/eval.json" for m in res},
                "env_steps": max(r["env_steps"]["deploy_adaptation"] for r in res.values()),
            }

        if not run(f"deploy/{agent}", dep):
            return Stages(stages, f"deploy/{agent}")
    return Stages(stages, None)


def write_report(out: Path, cfg: PipelineConfig, env_rows: list[dict], stages: Stages) -> Path:
    lines = [f"# remap-jax pipeline report (preset `{cfg.preset}`)", "", f"Device: {device_name()}. Agents: {', '.join(cfg.agents)}.", ""]
    if stages.stopped:
        lines += [f"**Partial**: stopped by `--max-wall-s` in stage `{stages.stopped}`; rerunning the command continues it.", ""]
    cols = list(EVAL_METRICS)
    for agent in cfg.agents:
        lines += [f"## {agent}", "", "Squared tracking error per high-level step (mean over seeds, std in brackets).", ""]
        rows = [{"": "paper (HalfCheetah)", **PAPER_HALFCHEETAH}]
        for mode in TARGET_SOURCES:
            p = out / "deploy" / agent / mode / "eval.json"
            if p.exists():
                ev = json.loads(p.read_text())
                rows.append({"": f"ours, target_source={mode}", **{c: f"{ev[c]:.3g} ({ev[c + '_std']:.2g})" for c in cols}})
        lines += [markdown_table(rows, ["", *cols]), ""]
        for mode in TARGET_SOURCES:
            d = Path("deploy") / agent / mode
            if (out / d / "mse_per_step.png").exists():
                lines += [f"![{agent} {mode} MSE]({d / 'mse_per_step.png'}) ![{agent} {mode} tracking]({d / 'tracking.png'})", ""]
    lines += ["## Env steps and wall time per stage", ""]
    srows = []
    for name, rec in stages.records.items():
        key = "meta" if name == "meta" else name.split("/")[1] if name.startswith("low_level") else "deploy_adaptation"
        # the group stage's env steps are its bodies' (their own rows count them)
        srows.append({"stage": name, "env_steps": rec.get("env_steps") if key != "group" else None, "paper env steps": PAPER_ENV_STEPS.get(key),
                      "wall_s": "in low_level/group" if rec.get("in_group") else rec.get("wall_s"), "finished": rec.get("finished", True), "source": rec.get("source", "")})  # fmt: skip
    total = sum(int(r["env_steps"] or 0) for r in srows)
    srows.append({"stage": "total", "env_steps": total, "paper env steps": 38.1e6})
    lines += [markdown_table(srows, ["stage", "env_steps", "paper env steps", "wall_s", "finished", "source"]), ""]
    lines += ["## Stage `envs`: random-action rollouts", "",
              markdown_table(env_rows, ["env", "num_envs", "steps", "env_steps", "steps_per_s", "compile_s", "episodes_ended", "mean_reward"]), ""]  # fmt: skip
    path = out / "report.md"
    path.write_text("\n".join(lines) + "\n")
    return path


def run(
    cfg: PipelineConfig, out: Path, seed: int, train: str, meta_dir: str | None, low_dirs: dict[str, str], study: bool = False,
    resume: bool = False, max_wall_s: float | None = None,
) -> Path:  # fmt: skip
    """The whole job into ``out``; returns the report's path.  ``train``: ``auto`` (committed
    modules where there are some) or ``all``; ``meta_dir``/``low_dirs``: modules to use instead;
    ``study``: the plan's estimate is the study's."""
    # every given module is found and readable before the first stage (its record names a
    # missing or unreadable one)
    if meta_dir:
        module_record(meta_dir)
    for directory in low_dirs.values():
        controller_record(directory)
    # a finished stage is skipped, so rerunning the same command into the same folder is a resume
    rd = RunDir(out, cfg, resume=resume or (out / "config.json").exists(), tensorboard=False)
    t0 = time.perf_counter()
    clock = Clock(max_wall_s)
    sources = module_sources(cfg, train, meta_dir, low_dirs)
    print("\n".join([f"pipeline ({cfg.preset}) -> {out}:", *plan(cfg, sources, study, out)]), flush=True)
    rows = stage_envs(cfg, out, seed)
    rd.log(0, stage="envs", env_steps=sum(r["env_steps"] for r in rows), wall_s=time.perf_counter() - t0)
    stages = run_stages(cfg, out, seed, sources, Console(), clock)
    for i, (name, rec) in enumerate(stages.records.items()):
        rd.log(i + 1, stage=name, env_steps=rec.get("env_steps"), wall_s=rec.get("wall_s"), finished=rec.get("finished", True))
    rd.close()
    report = write_report(out, cfg, rows, stages)
    print(f"report: {report}")
    if stages.stopped:
        print(f"stopped by --max-wall-s in stage {stages.stopped}; rerun the same command to continue from its checkpoints")
    return report
