"""Env steps per second: our wrapped task env beside the raw brax/MJX env, same batch, same process.

"raw" is brax's own env (or, for the simplified agent, its bare dynamics) vmapped over the batch;
"wrapped" is the full training stack of :func:`envs.wrap` (task reward, episode limit with
truncation, auto-reset to new tasks from cached initial states, the default); "fresh reset" is
the same stack with ``reset_mode="fresh"`` (a full physics reset of done envs).  Both step with the same random actions inside one
``lax.scan`` under ``jit``.  Writes ``OUT/bench_envs.json`` and a table in ``docs/benchmarks.md``.

    python experiments/bench_envs.py --preset cpu --out runs/bench_envs
"""

from __future__ import annotations

import json
import sys
from collections.abc import Sequence
from pathlib import Path

import jax
import jax.numpy as jnp

import envs
from envs.simplified import PointState, point_step
from envs.wrappers import random_action_scan
from remap_jax.checkpoint import write_json
from remap_jax.cli import main_guard, parse
from remap_jax.config import ALL_ENVS, ConfigError
from remap_jax.runlog import device_name, markdown_table, time_calls, update_markdown_section

SIZES = {"smoke": (("simplified", "halfcheetah"), 2, 5), "cpu": (ALL_ENVS, 64, 100), "paper": (ALL_ENVS, 4096, 1000)}
DOCS = Path(__file__).resolve().parent.parent / "docs" / "benchmarks.md"


def _timed_scan(step_fn, state0, action_size: int, batch: int, steps: int, repeats: int) -> tuple[float, float]:
    """(compile seconds, best seconds per scan of ``steps`` steps)."""

    run = jax.jit(lambda s, k: random_action_scan(step_fn, s, k, (batch, action_size), steps)[0])
    _, compile_s, times = time_calls(lambda s, i: run(s, jax.random.PRNGKey(1 + i)), state0, repeats)
    return compile_s, min(times)


def bench_env(name: str, batch: int, steps: int, repeats: int = 3) -> dict:
    env = envs.make(name)
    wrapped = envs.wrap(env, batch)
    key = jax.random.PRNGKey(0)
    w_compile, w_s = _timed_scan(wrapped.step, jax.jit(wrapped.reset)(key), env.action_size, batch, steps, repeats)
    fresh = envs.wrap(env, batch, reset_mode="fresh")
    _, f_s = _timed_scan(fresh.step, jax.jit(fresh.reset)(key), env.action_size, batch, steps, repeats)
    if name == "simplified":
        p0 = PointState(jnp.zeros(batch), jnp.zeros(batch), jnp.ones(batch))
        raw_step = jax.vmap(lambda p, a: point_step(p, a, env.scfg))
        r_compile, r_s = _timed_scan(raw_step, p0, 1, batch, steps, repeats)
    else:
        raw = env.brax_env
        r_compile, r_s = _timed_scan(
            jax.vmap(raw.step), jax.jit(jax.vmap(raw.reset))(jax.random.split(key, batch)), env.action_size, batch, steps, repeats
        )
    n = batch * steps
    return {
        "env": name,
        "batch": batch,
        "steps": steps,
        "wrapped_steps_per_s": n / w_s,
        "raw_steps_per_s": n / r_s,
        "wrapped_fresh_reset_steps_per_s": n / f_s,
        "overhead_pct": 100.0 * (r_s and (w_s / r_s - 1.0)),
        "wrapped_compile_s": w_compile,
        "raw_compile_s": r_compile,
        "device": device_name(),
    }


def main(argv: Sequence[str] | None = None) -> list[dict]:
    def add(p):
        p.add_argument("--envs", nargs="+", default=None, help=f"subset of {ALL_ENVS}")
        p.add_argument("--batch", type=int, default=None)
        p.add_argument("--steps", type=int, default=None)
        p.add_argument("--repeats", type=int, default=3)
        p.add_argument("--no-docs", action="store_true", help="do not update docs/benchmarks.md")
        p.add_argument("--docs-from", default=None, help="only write the docs table from a saved bench_envs.json (e.g. one from a GPU)")

    run, _, ns = parse(argv, "bench_envs.py", None, add)
    if ns.docs_from:
        rows = json.loads(Path(ns.docs_from).read_text())
        write_docs(rows, run.preset)
        return rows
    names, batch, steps = SIZES[run.preset]
    names = tuple(ns.envs or names)
    batch, steps = ns.batch or batch, ns.steps or steps
    for n in names:
        if n not in ALL_ENVS:
            raise ConfigError("envs", n, f"one of {ALL_ENVS}")
    if batch <= 0 or steps <= 0:
        raise ConfigError("batch/steps", (batch, steps), "integers > 0")
    out = Path(run.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for n in names:
        rows.append(bench_env(n, batch, steps, ns.repeats))
        r = rows[-1]
        print(
            f"{n:12s} batch {batch:5d}  wrapped {r['wrapped_steps_per_s']:12,.0f}/s  raw {r['raw_steps_per_s']:12,.0f}/s  overhead {r['overhead_pct']:+.1f}%",
            flush=True,
        )
        write_json(out / "bench_envs.json", rows)
    if not ns.no_docs:
        write_docs(rows, run.preset)
    return rows


def write_docs(rows: list[dict], preset: str) -> str:
    """The markdown table of ``rows``, also written into ``docs/benchmarks.md``."""
    table = markdown_table(
        rows,
        [
            "env",
            "batch",
            "steps",
            "wrapped_steps_per_s",
            "raw_steps_per_s",
            "overhead_pct",
            "wrapped_fresh_reset_steps_per_s",
            "wrapped_compile_s",
            "raw_compile_s",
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


if __name__ == "__main__":
    main_guard(main)
    sys.exit(0)
