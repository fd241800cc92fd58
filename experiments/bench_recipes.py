"""Low-level recipes side by side at equal wall seconds on one device, in one process: for each
body, each recipe's controller trained alone for ``--seconds`` (compilation and prefill
included, as a user's run spends them), its training tracking error logged against the
seconds, and the fixed test commands (:data:`remap_jax.low_level.TEST_COMMANDS`, 400 steps) scored
at ``--evals`` points along the way.

    python experiments/bench_recipes.py --agents halfcheetah hopper --recipes paper fast --seconds 240 --out runs/bench_recipes

A recipe is a preset's low-level config (``paper``: one update of batch 256 per env step, the
authors' ratio; ``fast``: 1024 envs, batch 4096, 16 updates per vectorized step; any preset
name works).  Rows (per body and recipe: env steps, gradient updates, the last training
tracking error, each evaluation's mean final error over the test commands, its fall rate and
the seconds it came at) go to ``OUT/bench_recipes.json``, one plot per body to
``OUT/recipes_<agent>.png`` (tracking error against seconds, a line per recipe, the fixed-command
errors as points), the table to ``docs/benchmarks.md`` (with ``--docs``). The evaluations'
own seconds are not counted as training seconds.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

# only the command line's modules here (no JAX): --help answers before JAX loads
from remap_jax.cli import add_docs_flags, main_guard, parse
from remap_jax.config import BODIES, PRESETS, ConfigError


def main(argv: Sequence[str] | None = None) -> list[dict]:
    def add(p):
        p.add_argument("--agents", nargs="+", default=list(BODIES), choices=BODIES)
        p.add_argument("--recipes", nargs="+", default=["paper", "fast"], choices=PRESETS)
        p.add_argument("--seconds", type=float, default=240.0)
        p.add_argument("--evals", type=int, default=3, help="test-command evaluations along each run")
        p.add_argument("--eval-steps", type=int, default=400)
        p.add_argument("--eval-episodes", type=int, default=4)
        p.add_argument("--chunk-steps", type=int, default=None, help="vectorized steps between logs (default: the preset's)")
        add_docs_flags(p, "docs/benchmarks.md")

    run, _, ns = parse(argv, "bench_recipes.py", None, add)
    if ns.seconds <= 0 or ns.evals < 1 or ns.eval_steps < 1 or ns.eval_episodes < 1:
        raise ConfigError("--seconds/--evals/--eval-steps/--eval-episodes", (ns.seconds, ns.evals, ns.eval_steps, ns.eval_episodes), "> 0")
    if ns.chunk_steps is not None and ns.chunk_steps < 1:
        raise ConfigError("chunk_steps", ns.chunk_steps, "an integer >= 1")
    from remap_jax.runs.bench_recipes import run as bench  # after the command line: JAX loads here

    return bench(run, ns)


if __name__ == "__main__":
    main_guard(main)
    sys.exit(0)
