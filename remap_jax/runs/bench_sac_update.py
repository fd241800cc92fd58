"""SAC gradient updates alone (no env), as ``experiments/bench_sac_update.py`` times them: the
trainer's update nest on a random replay per variant (unroll, flat Adam, stacked critics), each
XLA flag set in a fresh interpreter, and the table of ``docs/benchmarks.md``."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path

import jax
import jax.flatten_util
import jax.numpy as jnp

from remap_jax import replay
from remap_jax.config import ConfigError, SACConfig
from remap_jax.hparams import SACHParams
from remap_jax.report import BENCHMARKS, markdown_table, update_markdown_section
from remap_jax.runs.runlog import device_name, time_calls
from remap_jax.sac import losses as L
from remap_jax.sac.agent import make_agent
from remap_jax.sac.train import update_scan

FLAG_SETS = {
    "default": "",
    "graphs": "--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,CONDITIONAL,WHILE --xla_gpu_graph_min_graph_size=1",
}
DOCS = BENCHMARKS
SIZES = {
    "smoke": [dict(name="tiny", hidden=(16, 16), batch=32, obs=8, act=2, steps=4, updates=2)],
    "cpu": [dict(name="small", hidden=(64, 64), batch=128, obs=18, act=6, steps=16, updates=8)],
    "paper": [dict(name="bench (256,256) b512", hidden=(256, 256), batch=512, obs=18, act=6, steps=64, updates=8),
              dict(name="low-level 4x300 b256", hidden=(300,) * 4, batch=256, obs=22, act=6, steps=64, updates=8)],
}  # fmt: skip


def time_variant(size: dict, unroll: int, repeats: int, seed: int, flat: bool = False, stacked: bool = False) -> dict:
    """Updates/s of ``size['steps']`` x ``size['updates']`` updates with the inner scan unrolled."""
    cfg = dataclasses.replace(SACConfig(), hidden=size["hidden"], batch_size=size["batch"], grad_updates_per_step=size["updates"],
                              update_unroll=unroll, replay_size=100_000, flat_optimizer=flat, stacked_critics=stacked)  # fmt: skip
    agent, hp = make_agent(size["obs"], size["act"], cfg), SACHParams.default()
    k = jax.random.split(jax.random.PRNGKey(seed), 6)
    n = cfg.replay_size
    data = L.Transition(jax.random.normal(k[0], (n, size["obs"])), jax.random.uniform(k[1], (n, size["act"]), minval=-1, maxval=1),
                        jax.random.normal(k[2], (n,)), jax.random.normal(k[3], (n, size["obs"])), jnp.zeros(n), jnp.zeros(n))  # fmt: skip
    buffer = replay.add(replay.init(jax.tree_util.tree_map(lambda x: x[0], data), n), data)

    @jax.jit
    def chunk(state, key):
        def one(st, k):
            return update_scan(agent, cfg, st, buffer, hp, k)[0], None

        return jax.lax.scan(one, state, jax.random.split(key, size["steps"]))[0]

    state = agent.init(k[4], hp)
    # matrix multiplications in one update (each a kernel launch on the GPU, where the update is latency-bound)
    batch = jax.tree_util.tree_map(lambda x: x[: cfg.batch_size], data)
    matmuls = str(jax.make_jaxpr(lambda st: agent.update(st, batch, hp, k[5]))(state)).count("dot_general")
    state, compile_s, times = time_calls(lambda st, i: chunk(st, jax.random.fold_in(k[5], i)), state, repeats)
    per_call = sorted(times)[len(times) // 2]
    n_up = size["steps"] * size["updates"]
    finite = bool(jnp.all(jnp.isfinite(jax.flatten_util.ravel_pytree(state.critic_params)[0])))
    return {"size": size["name"], "unroll": unroll, "flat_optimizer": flat, "stacked_critics": stacked, "updates_per_s": n_up / per_call,
            "ms_per_update": 1e3 * per_call / n_up, "matmuls_per_update": matmuls, "compile_s": compile_s, "finite": finite}  # fmt: skip


def variants(unrolls: Sequence[int], stacked_only: bool = False) -> list[tuple[int, bool, bool]]:
    """``(unroll, flat Adam, stacked critics)`` to time: every unroll with the default layout,
    then flat Adam and flat Adam with stacked critics at unroll 1 and the largest unroll; with
    ``stacked_only`` just flat Adam with and without stacked critics at unroll 1."""
    if stacked_only:
        return [(1, True, False), (1, True, True)]
    ends = sorted({1, max(unrolls)})
    return [*((u, False, False) for u in unrolls), *((u, True, False) for u in ends), *((u, True, True) for u in ends)]


def child(preset: str, flags: str, unrolls: Sequence[int], repeats: int, seed: int, stacked_only: bool = False) -> list[dict]:
    rows = []
    for size in SIZES[preset]:
        for u, flat, stacked in variants(unrolls, stacked_only):
            row = {"flags": flags, "device": device_name(), "jax": jax.__version__, **time_variant(size, u, repeats, seed, flat, stacked)}
            print(json.dumps(row), flush=True)
            rows.append(row)
    return rows


def write_docs(rows: list[dict], preset: str, section: str) -> str:
    # the baseline: the default layout at unroll 1 (flat Adam in the --stacked-only table)
    flat_base = all(r["flat_optimizer"] for r in rows)
    base = {r["size"]: r["ms_per_update"] for r in rows
            if r["flags"] == "default" and r["unroll"] == 1 and r["flat_optimizer"] == flat_base and not r.get("stacked_critics")}  # fmt: skip
    table = [{"device": r["device"], "networks, batch": r["size"], "XLA flags": r["flags"], "unroll": r["unroll"],
              "flat Adam": "yes" if r["flat_optimizer"] else "no", "stacked critics": "yes" if r.get("stacked_critics") else "no",
              "matmuls/update": r.get("matmuls_per_update", "-"), "updates/s": f"{r['updates_per_s']:,.0f}", "ms/update": f"{r['ms_per_update']:.3f}",
              "vs base": f"{base[r['size']] / r['ms_per_update']:.2f}x" if r["size"] in base else "-",
              "compile s": f"{r['compile_s']:.1f}"} for r in rows]  # fmt: skip
    flag_text = ", ".join(f"`{k}` = `{v or '(none)'}`" for k, v in FLAG_SETS.items())
    body = ("SAC gradient updates alone (`experiments/bench_sac_update.py`, random replay, no env): the nest "
            "of the trainer (env-step scan over an update scan of 8), median of timed calls after a compiling "
            f"warm-up. Flag sets: {flag_text}. 'vs base': against the {'flat Adam' if flat_base else 'default'} layout, "
            "unroll 1, default flags.\n\n"
            + markdown_table(table, list(table[0])))  # fmt: skip
    update_markdown_section(DOCS, section, body, title="Benchmarks")
    return body


def bench(script: str, preset: str, flag_sets: Sequence[str] | None, unrolls: Sequence[int], repeats: int, seed: int,
          stacked_only: bool, out: Path, docs: bool) -> list[dict]:  # fmt: skip
    """Time every flag set, each in a fresh interpreter running ``script --child`` (XLA reads its
    flags once at start); rows go to ``out/bench_sac_update.json`` after each and, with ``docs``,
    the table into ``docs/benchmarks.md``.  ``flag_sets``: names of :data:`FLAG_SETS` (``None``:
    all); an unknown one is refused before anything runs.  A flag set that fails is reported and
    left out."""
    flag_sets = list(FLAG_SETS) if flag_sets is None else list(flag_sets)
    unknown = [f for f in flag_sets if f not in FLAG_SETS]
    if unknown:
        raise ConfigError("flag_sets", tuple(unknown), f"names among {list(FLAG_SETS)}")
    out.mkdir(parents=True, exist_ok=True)
    rows: list[dict] = []
    for name in flag_sets:
        part = out / f"rows_{name}.json"
        env = {**os.environ, "XLA_FLAGS": (os.environ.get("XLA_FLAGS", "") + " " + FLAG_SETS[name]).strip()}
        cmd = [sys.executable, script, "--preset", preset, "--out", str(part), "--child", name, "--repeats", str(repeats),
               "--seed", str(seed), "--unrolls", *map(str, unrolls), *(["--stacked-only"] if stacked_only else [])]  # fmt: skip
        proc = subprocess.run(cmd, env=env)
        if proc.returncode != 0:
            print(f"flag set {name!r} failed (exit {proc.returncode}); its rows are missing", flush=True)
            continue
        rows += json.loads(part.read_text())
        part.unlink()
        (out / "bench_sac_update.json").write_text(json.dumps(rows, indent=1))
    if rows and docs:
        # the --stacked-only tables are kept per device (the full table keeps its older, device-less key)
        section = f"bench_sac_update_{preset}" + (f"_stacked {rows[0]['device']}" if stacked_only else "")
        print(write_docs(rows, preset, section))
    return rows
