"""A saved controller in its compact form (:func:`remap_jax.low_level.save_compact_controller`):
its networks and observation statistics as one ``compact.npz`` beside its ``controller.json``,
without the optimiser state and the target critics (a few MB instead of tens; ``--no-critic``:
the actor and statistics alone, what deployment needs, well under 1 MB).

    python experiments/compact_controller.py --low runs/low_group/halfcheetah --out checkpoints/halfcheetah_fast

Every program that loads a controller (``deploy_eval.py``, ``eval_controller.py``,
``--continue-from``) reads the compact form like the full one; going on from it restarts Adam
and starts the targets at the critics.  ``--out`` must not hold a controller already.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

# only the command line's modules here (no JAX): --help answers before JAX loads
from remap_jax.cli import main_guard


def parse(argv: Sequence[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="compact_controller.py", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--low", required=True, help="a saved controller/ or its run dir")
    p.add_argument("--out", required=True, help="a new folder for the compact controller")
    p.add_argument("--no-critic", action="store_true", help="leave the critics out (deployment needs only the actor)")
    return p.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> Path:
    ns = parse(argv)
    from remap_jax.runs.compact_controller import compact  # after the command line: JAX loads here

    return compact(ns.low, Path(ns.out), ns.no_critic)


if __name__ == "__main__":
    main_guard(main)
    sys.exit(0)
