"""Keep one body's best saved controller by the score on the validation commands, as a group
run with several seeds does at its end (``low_level_group.py --seeds N``), for controllers
from anywhere: the exports of a run stopped before its selection (a GPU lease that ended),
or a new run's members set against the committed controller.

    python experiments/select_controller.py --candidates runs/fast/hopper_s0 runs/fast/hopper_s1 committed=checkpoints/hopper --out runs/hopper_kept

Each candidate (``NAME=DIR`` or ``DIR``, a run dir or its ``controller/``) runs ``--episodes``
deterministic episodes of ``--steps`` steps of each validation command
(:data:`remap_jax.low_level.VALIDATION_COMMANDS`, never the test ones) with keys fixed by
``--seed``: at the defaults the scores equal those of the group's own ``selection.json``, so
controllers of different runs compare.  ``OUT`` becomes a copy of the kept candidate's folder
with ``selection.json`` (every candidate's validation report, folder and env steps) and
``test_commands.json`` (the kept one on :data:`remap_jax.low_level.TEST_COMMANDS`, held and
switching).  ``OUT`` must not exist (nothing saved is overwritten).  It runs on a CPU as well
as a GPU.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

# only the command line's modules here (no JAX): --help answers before JAX loads
from remap_jax.cli import main_guard


def parse(argv: Sequence[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="select_controller.py", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--candidates", nargs="+", required=True, metavar="NAME=DIR|DIR", help="saved controllers of one body")
    p.add_argument("--out", required=True, help="a new folder for the kept controller")
    p.add_argument("--steps", type=int, default=400, help="steps of the validation and test command episodes")
    p.add_argument("--episodes", type=int, default=10, help="episodes per validation and test command")
    p.add_argument("--seed", type=int, default=0)
    return p.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> dict:
    ns = parse(argv)
    from remap_jax.runs.select_controller import candidate_dirs, select  # after the command line: JAX loads here

    return select(candidate_dirs(ns.candidates), Path(ns.out), ns.seed, ns.steps, ns.episodes)


if __name__ == "__main__":
    main_guard(main)
    sys.exit(0)
