"""Env steps per second of our wrapped task env beside the raw brax/MJX env, as
``experiments/bench_envs.py`` runs it."""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from pathlib import Path

import jax
import jax.numpy as jnp

import envs
from envs.simplified import PointState, point_step
from envs.wrappers import random_action_scan
from remap_jax.cli import RunArgs
from remap_jax.config import ALL_ENVS, ConfigError
from remap_jax.report import BENCHMARKS, markdown_table, update_markdown_section, write_json
from remap_jax.runs.runlog import device_name, time_calls

SIZES = {"smoke": (("simplified", "halfcheetah"), 2, 5), "cpu": (ALL_ENVS, 64, 100), "paper": (ALL_ENVS, 4096, 1000)}
DOCS = BENCHMARKS


def _timed_scan(step_fn, state0, action_size: int, batch: int, steps: int, repeats: int) -> tuple[float, float]:
    """(compile seconds, best seconds per scan of ``steps`` steps)."""

    run = jax.jit(lambda s, k: random_action_scan(step_fn, s, k, (batch, action_size), steps)[0])
    _, compile_s, times = time_calls(lambda s, i: run(s, jax.random.PRNGKey(1 + i)), state0, repeats)
    return compile_s, min(times)


VARIANTS = ("wrapped", "raw", "fresh", "always", "brax_wrap")
COLUMNS = {"wrapped": "wrapped_steps_per_s", "raw": "raw_steps_per_s", "fresh": "wrapped_fresh_reset_steps_per_s",
           "always": "wrapped_restart_always_steps_per_s", "brax_wrap": "brax_wrap_steps_per_s"}  # fmt: skip


def bench_env(name: str, batch: int, steps: int, repeats: int = 3, variants: Sequence[str] = VARIANTS[:3]) -> dict:
    """Steps/s of each of ``variants``: ``wrapped`` (our stack, :func:`envs.wrap`), ``raw``
    (brax's env vmapped, no wrappers), ``fresh`` (ours with ``reset_mode="fresh"``),
    ``always`` (ours with ``restart_branch="always"``: no ``lax.cond``), ``brax_wrap``
    (brax's own training stack, ``brax.envs.training.wrap``: episode limit, vmap, auto-reset
    to its cached first state; MJX bodies only)."""
    env = envs.make(name)
    key = jax.random.PRNGKey(0)
    row, compile_s = {"env": name, "batch": batch, "steps": steps}, {}

    def ours(**kw):
        stack = envs.wrap(env, batch, **kw)
        return stack.step, jax.jit(stack.reset)(key)

    def raw():
        if name == "simplified":
            p0 = PointState(jnp.zeros(batch), jnp.zeros(batch), jnp.ones(batch))
            return jax.vmap(lambda p, a: point_step(p, a, env.scfg)), p0
        return jax.vmap(env.brax_env.step), jax.jit(jax.vmap(env.brax_env.reset))(jax.random.split(key, batch))

    def brax_wrap():
        from brax.envs.wrappers.training import wrap as brax_training_wrap

        stack = brax_training_wrap(env.brax_env, episode_length=env.cfg.horizon)
        # its step returns info entries and dtypes its reset lacks: one step first, or every
        # timed call (fed the last one's state) would compile the scan anew
        s0 = jax.jit(stack.reset)(jax.random.split(key, batch))
        return stack.step, jax.jit(stack.step)(s0, jnp.zeros((batch, env.action_size)))

    makers = {"wrapped": ours, "raw": raw, "fresh": lambda: ours(reset_mode="fresh"), "always": lambda: ours(restart_branch="always"),
              "brax_wrap": brax_wrap}  # fmt: skip
    for v in variants:
        if v == "brax_wrap" and name == "simplified":
            continue
        step, state0 = makers[v]()
        compile_s[v], secs = _timed_scan(step, state0, env.action_size, batch, steps, repeats)
        row[COLUMNS[v]] = batch * steps / secs
    if "wrapped" in variants and "raw" in variants:
        row["overhead_pct"] = 100.0 * (row["raw_steps_per_s"] / row["wrapped_steps_per_s"] - 1.0)
    row.update({f"{v}_compile_s": c for v, c in compile_s.items()})
    row["device"] = device_name()
    return row


def run(args: RunArgs, ns: argparse.Namespace) -> list[dict]:
    """The benchmark once its command line is read (``args``: the common flags, ``ns``: its own)."""
    if ns.docs_from:
        rows = json.loads(Path(ns.docs_from).read_text())
        write_docs(rows, args.preset)
        return rows
    variants = tuple(ns.variants or VARIANTS[:3])
    unknown = [v for v in variants if v not in VARIANTS]
    if unknown:
        raise ConfigError("variants", tuple(unknown), f"names among {VARIANTS}")
    names, batch, steps = SIZES[args.preset]
    names = tuple(ns.envs or names)
    batch, steps = ns.batch or batch, ns.steps or steps
    for n in names:
        if n not in ALL_ENVS:
            raise ConfigError("envs", n, f"one of {ALL_ENVS}")
    if batch <= 0 or steps <= 0:
        raise ConfigError("batch/steps", (batch, steps), "integers > 0")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for n in names:
        rows.append(bench_env(n, batch, steps, ns.repeats, variants))
        print(
            f"{n:12s} batch {batch:5d}  " + "  ".join(f"{v} {rows[-1][COLUMNS[v]]:12,.0f}/s" for v in variants if COLUMNS[v] in rows[-1]),
            flush=True,
        )
        write_json(out / "bench_envs.json", rows)
    if ns.docs:
        write_docs(rows, args.preset)
    return rows


def write_docs(rows: list[dict], preset: str) -> str:
    """The markdown table of ``rows``, also written into ``docs/benchmarks.md``."""
    table = markdown_table(
        rows,
        [
            "env",
            "batch",
            "steps",
            *(c for c in COLUMNS.values() if any(c in r for r in rows)),
            "overhead_pct",
            *(c for c in ("wrapped_compile_s", "raw_compile_s") if any(c in r for r in rows)),
        ],
    )
    print(table)
    dev, batch = rows[0]["device"], rows[0]["batch"]
    update_markdown_section(
        DOCS,
        f"bench_envs {dev} batch {batch}",
        f"### Env steps/s, {dev}, batch {batch} (`experiments/bench_envs.py --preset {preset}`)\n\n{table}\n",
        title="Benchmarks",
    )
    return table
