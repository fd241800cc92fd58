"""Several bodies' controllers timed one after another and as one group program, as
``experiments/bench_group.py`` runs it."""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable
from pathlib import Path

import jax
import numpy as np

from remap_jax.cli import RunArgs
from remap_jax.config import ConfigError, low_level_group_preset
from remap_jax.hparams import SACHParams
from remap_jax.low_level import make_low_level
from remap_jax.low_level_group import make_low_level_group
from remap_jax.report import BENCHMARKS, markdown_table, update_markdown_section, write_json
from remap_jax.runs.runlog import device_name, time_calls

DOCS = BENCHMARKS


def time_chunks(init: Callable, chunk: Callable, steps: int, repeats: int, seed: int, *init_args) -> dict:
    """Median wall seconds of ``chunk(state, hp, steps)`` after a compiling call; the state is
    ``init(key, hp, *init_args)`` (the group's budgets)."""
    hp = SACHParams.default()
    t0 = time.perf_counter()
    state = jax.block_until_ready(jax.jit(init)(jax.random.PRNGKey(seed), hp, *init_args))
    init_s = time.perf_counter() - t0
    run = jax.jit(chunk, static_argnums=2)  # as the training programs jit it (the compile cache serves both)
    _, first_s, times = time_calls(lambda st, _: run(st, hp, steps)[0], state, repeats)
    return {"init_s": init_s, "first_chunk_s": first_s, "chunk_s": float(np.median(times)), "chunk_s_all": times}


def table(rows: list[dict]) -> str:
    """The markdown table (with its caption) of :func:`main`'s rows."""
    r0 = rows[0]
    t = [{"run": r["run"], "bodies": r["bodies"], "s per chunk": f"{r['chunk_s']:.3g}", "env steps/s": f"{r['env_steps_per_s']:,.0f}",
          "grad updates/s": f"{r['updates_per_s']:,.0f}", "compile + prefill s": f"{r['init_s'] + r['first_chunk_s'] - r['chunk_s']:.0f}",
          "speed-up": f"{r['speedup_vs_one_after_another']:.2f}x" if "speedup_vs_one_after_another" in r else ""} for r in rows]  # fmt: skip
    return (f"`experiments/bench_group.py --preset {r0['preset']}` on {r0['device']}: {r0['num_envs']} envs and "
            f"{r0['grad_updates_per_step']} updates of batch {r0['batch_size']} per vectorized step per body, chunks of {r0['steps']} "
            f"vectorized steps, median of {r0['repeats']}. 'one after another' sums the bodies' own times; 'group' is one program "
            "for all (its env steps and updates are every body's together).\n\n" + markdown_table(t, list(t[0])))  # fmt: skip


def run(args: RunArgs, ns: argparse.Namespace) -> list[dict]:
    """The benchmark once its command line is read (``args``: the common flags, ``ns``: its own)."""
    if ns.docs_from:
        rows = json.loads(Path(ns.docs_from).read_text())
        body = table(rows)
        update_markdown_section(DOCS, f"bench_group_{rows[0]['preset']} {rows[0]['device']}", body, title="Benchmarks")
        print(body)
        return rows
    if ns.steps < 1 or ns.repeats < 1:
        raise ConfigError("--steps/--repeats", (ns.steps, ns.repeats), "integers >= 1")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    group = low_level_group_preset(args.preset, ns.agents)
    sac = group.bodies[0].sac
    env_steps, updates = ns.steps * sac.num_envs, ns.steps * sac.grad_updates_per_step  # per body per chunk
    dev = device_name()
    print(f"device: {dev}; {len(ns.agents)} bodies, {sac.num_envs} envs, {sac.grad_updates_per_step} updates of batch {sac.batch_size} "
          f"per vectorized step, chunks of {ns.steps} steps", flush=True)  # fmt: skip
    rows = []

    def record(row: dict) -> None:
        row.update(device=dev, preset=args.preset, steps=ns.steps, repeats=ns.repeats, num_envs=sac.num_envs,
                   grad_updates_per_step=sac.grad_updates_per_step, batch_size=sac.batch_size,
                   env_steps_per_s=row["env_steps"] / row["chunk_s"], updates_per_s=row["updates"] / row["chunk_s"])  # fmt: skip
        print(row, flush=True)
        rows.append(row)
        write_json(out / "bench_group.json", rows)

    for cfg in group.bodies:
        prog = make_low_level(cfg)
        record({"run": cfg.env.name, "bodies": 1, "env_steps": env_steps, "updates": updates,
                **time_chunks(prog.init, prog.run_chunk, ns.steps, ns.repeats, args.seed)})  # fmt: skip
    n = len(group.bodies)
    record({"run": "one after another", "bodies": n, "env_steps": n * env_steps, "updates": n * updates,
            "chunk_s": sum(r["chunk_s"] for r in rows), "init_s": sum(r["init_s"] for r in rows),
            "first_chunk_s": sum(r["first_chunk_s"] for r in rows)})  # fmt: skip
    prog = make_low_level_group(group)
    record({"run": "group", "bodies": n, "env_steps": n * env_steps, "updates": n * updates,
            **time_chunks(prog.init, prog.run_chunk, ns.steps, ns.repeats, args.seed, prog.budget)})  # fmt: skip
    seq, grp = rows[-2], rows[-1]
    grp["speedup_vs_one_after_another"] = seq["chunk_s"] / grp["chunk_s"]
    write_json(out / "bench_group.json", rows)
    body = table(rows)
    print(body)
    if ns.docs:
        update_markdown_section(DOCS, f"bench_group_{args.preset} {dev}", body, title="Benchmarks")
    return rows
