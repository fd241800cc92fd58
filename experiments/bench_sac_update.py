"""Gradient updates/s of the SAC learner alone (no env): where the time of an update goes.

    python experiments/bench_sac_update.py --preset paper --out runs/bench_sac_update

The update loop of :mod:`remap_jax.sac.train` is a scan of ``steps`` env steps, each followed by
a scan of ``updates`` gradient updates on batches sampled from the replay buffer.  This script
runs exactly that nest on a buffer of random transitions (the env step left out) for two network
sizes (the benchmark's (256, 256) with batch 512 and the low-level controllers' 4x300 with batch
256) and times each variant:

* ``unroll``: ``lax.scan(..., unroll=n)`` of the inner update scan (``SACConfig.update_unroll``);
* ``flat Adam``: each network's Adam over its raveled parameters (``SACConfig.flat_optimizer``);
* ``stacked critics``: the twin critics as one vmapped ensemble, each layer of both one batched
  matmul (``SACConfig.stacked_critics``; ``--stacked-only`` times just flat Adam with and
  without it, into a table of its own);
* XLA flag sets, each in a fresh interpreter (``--child``) since flags are read once at start:
  ``default`` and ``graphs`` (loops and conditionals captured as CUDA graphs through
  ``--xla_gpu_enable_command_buffer``, so one launch replays a whole loop body).

Numbers are the median of ``repeats`` timed calls after a compiling warm-up, with the device
synchronised around each.  Rows go to ``OUT/bench_sac_update.json`` and the table to
``docs/benchmarks.md``.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from pathlib import Path

# only the command line's modules here (no JAX): --help answers before JAX loads
from remap_jax.cli import add_docs_flags, main_guard, parse


def main(argv: Sequence[str] | None = None) -> list[dict]:
    def add(p):
        p.add_argument("--flag-sets", nargs="+", default=None, help="XLA flag sets to time (default: all: default, graphs)")
        p.add_argument("--unrolls", nargs="+", type=int, default=[1, 8])
        p.add_argument("--repeats", type=int, default=5)
        add_docs_flags(p, "docs/benchmarks.md")
        p.add_argument("--stacked-only", action="store_true", help="only flat Adam with and without stacked critics (a table of its own)")
        p.add_argument("--child", default=None, help=argparse.SUPPRESS)

    _, _, ns = parse(argv, "bench_sac_update.py", None, add)
    from remap_jax.runs import bench_sac_update as bench_run  # after the command line: JAX loads here

    if ns.child is not None:
        rows = bench_run.child(ns.preset, ns.child, ns.unrolls, ns.repeats, ns.seed, ns.stacked_only)
        Path(ns.out).write_text(json.dumps(rows))
        return rows
    return bench_run.bench(__file__, ns.preset, ns.flag_sets, ns.unrolls, ns.repeats, ns.seed, ns.stacked_only, Path(ns.out), ns.docs)


if __name__ == "__main__":
    main_guard(main)
