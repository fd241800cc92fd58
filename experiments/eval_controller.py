"""Evaluate a saved low-level controller on explicit commands, held or switching.

    python experiments/eval_controller.py --low checkpoints/halfcheetah --out runs/eval_hc
    python experiments/eval_controller.py --low runs/low_group/hopper --commands goal_forward=3 velocity_backward=-2 \\
        --switch-every 100 --steps 400 --out runs/eval_hopper_switch

Each command (``TASK=TARGET``; a goal in m from the start, a velocity in m/s; default: the test
commands, :data:`remap_jax.low_level.TEST_COMMANDS`, goal +-3 and +-7 m, velocity +-1, +-2 and
+-3 m/s) runs ``--episodes`` deterministic episodes of ``--steps`` steps from the body's reset
distribution.  Held (the default), every episode keeps its command; with ``--switch-every N``
every episode cycles through the commands, one every ``N`` steps (episode ``e`` of command
``c`` starts at ``c``).  ``OUT/eval_commands.json`` gets, per command, the mean absolute error
``|Phi_u(s) - m|`` over the episode (or the command's phases) and over its last 100 steps, the
fall rate, and the bar of the fixed-command test (goal 0.15 m, velocity 0.25 m/s over the last
100 of 400 steps), plus ``within_tolerance`` and the ``score`` a group's member is chosen by;
``OUT/command_tracking.png`` shows an episode.  It runs on a CPU as well as a GPU; ``OUT`` must
not hold an evaluation already (nothing saved is overwritten).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

# only the command line's modules here (no JAX): --help answers before JAX loads
from remap_jax.cli import main_guard


def parse(argv: Sequence[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="eval_controller.py", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--low", required=True, help="a saved controller/ or its run dir")
    p.add_argument("--out", required=True, help="folder for eval_commands.json and the plot")
    p.add_argument("--commands", nargs="+", default=None, metavar="TASK=TARGET", help="default: the test commands")
    p.add_argument("--switch-every", type=int, default=0, help="steps per command when cycling (0: each command held)")
    p.add_argument("--steps", type=int, default=400)
    p.add_argument("--episodes", type=int, default=8, help="episodes per command")
    p.add_argument("--seed", type=int, default=0)
    return p.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> dict:
    ns = parse(argv)
    from remap_jax.low_level import parse_command
    from remap_jax.runs.eval_controller import evaluate  # after the command line: JAX loads here

    commands = None if ns.commands is None else tuple(parse_command(c) for c in ns.commands)
    return evaluate(ns.low, Path(ns.out), commands, ns.switch_every, ns.steps, ns.episodes, ns.seed)


if __name__ == "__main__":
    main_guard(main)
    sys.exit(0)
