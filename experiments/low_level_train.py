"""Train one body's SMAI controller under the curriculum (paper section `lowlevelpretrain`).

    python experiments/low_level_train.py --agent halfcheetah --preset paper --out runs/low_halfcheetah
    python experiments/low_level_train.py --agent halfcheetah --preset paper --out runs/low_halfcheetah --resume

The program is :func:`remap_jax.low_level.make_low_level` (SAC on the SMAI-wrapped, vmapped MJX
body), run in jitted chunks of ``chunk_steps`` vectorized env steps until the curriculum has
run ``epochs`` epochs, or until ``--max-env-steps`` (a budget, prefill included; checked
between chunks; ``--paper-budget``: the paper's env steps for the body) is spent, whichever
comes first.  Writes ``config.json``, ``metrics.jsonl``
(reward, tracking error, epoch, horizon, losses, env steps, wall time), TensorBoard events,
orbax checkpoints (``--resume`` continues from the newest), and at the end: ``controller/``
(what deployment loads), ``eval_commands.json`` (per-channel tracking error on fixed commands
and on a schedule with switches), ``reward_curve.png`` and ``command_tracking.png`` (also after
a stop by ``--max-wall-s``, with ``finished: false``).

``--continue-from DIR/controller`` goes on from a saved controller when the run's checkpoints
(which hold the replay buffer, too large to carry between machines) are gone: the agent
(parameters, optimiser and observation statistics) is loaded, the curriculum starts at the
controller's epoch and the counters at its env steps; the replay buffer starts afresh with the
usual random-action prefill.  The new run directory records where it came from.  The run may
change how training goes on (``--epochs``, ``--sac.grad-updates-per-step``, ``--sac.num-envs``...,
:data:`remap_jax.config.CONTINUE_MAY_DIFFER`), not what the controller is; ``continued_from.json``
lists the changed fields.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path

# only the command line's modules here (no JAX): --help answers before JAX loads
from remap_jax.cli import main_guard, parse, print_summary
from remap_jax.config import BODIES, low_level_preset, paper_budget


def main(argv: Sequence[str] | None = None) -> dict:
    def add(p):
        p.add_argument("--agent", required=True, choices=BODIES)
        p.add_argument("--continue-from", default=None, help="a saved controller/ or its run dir (see the module docstring)")
        p.add_argument("--paper-budget", action="store_true", help="the paper's env steps for the body as --max-env-steps")

    run, cfg, ns = parse(argv, "low_level_train.py", lambda ns: low_level_preset(ns.preset, ns.agent), add, checkpoints=True)
    if ns.paper_budget:
        cfg = paper_budget(cfg)
    from remap_jax.runs.low_level_train import train  # after the command line: JAX loads here

    result = train(cfg, Path(run.out), run.seed, run.resume, run.max_wall_s, ns.continue_from, run.resume_step)
    print_summary(f"low_level_train.py {ns.agent}", result, run.out)
    return result


if __name__ == "__main__":
    main_guard(main)
    sys.exit(0)
