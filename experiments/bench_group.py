"""Bodies' controllers trained as one program (:mod:`remap_jax.low_level_group`) against each
body trained alone (:func:`remap_jax.low_level.make_low_level`), in one process.

    python experiments/bench_group.py --preset paper --agents halfcheetah ant walker2d hopper --out runs/bench_group

Every program is initialised (prefill included), runs one chunk of ``--steps`` vectorized env
steps to compile, then ``--repeats`` timed chunks (median).  Per body alone: seconds per chunk,
env steps/s and gradient updates/s; for the bodies one after another: the sum of their
seconds; for the group: its seconds per chunk of every body's ``--steps``, so the speed-up is
the sum over the group's time at equal env steps and equal updates per body.  The settings
are each body's preset (the SAC settings are the same for all).  Rows go to
``OUT/bench_group.json``; the table to ``docs/benchmarks.md`` (with ``--docs``).
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

# only the command line's modules here (no JAX): --help answers before JAX loads
from remap_jax.cli import add_docs_flags, main_guard, parse
from remap_jax.config import BODIES


def main(argv: Sequence[str] | None = None) -> list[dict]:
    def add(p):
        p.add_argument("--agents", nargs="+", default=list(BODIES), choices=BODIES)
        p.add_argument("--steps", type=int, default=20, help="vectorized env steps per timed chunk")
        p.add_argument("--repeats", type=int, default=3)
        add_docs_flags(p, "docs/benchmarks.md")
        p.add_argument("--docs-from", default=None, help="only write the docs table from a saved bench_group.json")

    run, _, ns = parse(argv, "bench_group.py", None, add)
    from remap_jax.runs.bench_group import run as bench  # after the command line: JAX loads here

    return bench(run, ns)


if __name__ == "__main__":
    main_guard(main)
    sys.exit(0)
