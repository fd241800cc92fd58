"""Where a baseline's training time goes: each part of a method's loop (the posterior, an env
step, a replay batch, an update, a loop step, the prior's refit, the per-chunk evaluation; RL2's
rollout and update) at a preset on a body, timed apart after compiling, with its share of a
chunk, and the loop step of ``--seeds`` training seeds vmapped.  Writes ``OUT/bench_baselines.json`` and, with ``--docs``, a table in
``docs/benchmarks.md``.

    python experiments/bench_baselines.py --preset fast --agent halfcheetah --methods melts pearl --out runs/bench_baselines
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

# only the command line's modules here (no JAX): --help answers before JAX loads
from remap_jax.cli import add_docs_flags, main_guard, parse
from remap_jax.config import ALL_ENVS, BASELINE_METHODS


def main(argv: Sequence[str] | None = None) -> list[dict]:
    def add(p):
        p.add_argument("--agent", default="halfcheetah", choices=ALL_ENVS)
        p.add_argument("--methods", nargs="+", default=list(BASELINE_METHODS), choices=BASELINE_METHODS)
        p.add_argument("--repeats", type=int, default=3)
        p.add_argument("--seeds", type=int, default=2, help="also time the loop step of this many seeds vmapped (1: not)")
        add_docs_flags(p, "docs/benchmarks.md")
        p.add_argument(
            "--docs-from", default=None, help="only write the docs table from a saved bench_baselines.json (e.g. one from a GPU)"
        )

    run, _, ns = parse(argv, "bench_baselines.py", None, add)
    from remap_jax.runs.bench_baselines import run as bench  # after the command line: JAX loads here

    return bench(run, ns)


if __name__ == "__main__":
    main_guard(main)
    sys.exit(0)
