"""A hyperparameter grid times seeds as one vmapped, jitted SAC program.

    python experiments/sweep.py --env simplified --preset cpu --out runs/sweep \\
        --grid lr_critic=1e-3,3e-4 tau=0.005,0.02 --seeds 3

Every member (grid point x seed) is one lane of ``jax.vmap`` over
:func:`remap_jax.env_train.make_env_train`'s ``run_chunk`` + ``evaluate``: one compile, one program
per round, all members on the GPU together.  With ``--devices N`` the members are spread over
N devices (``jax.shard_map`` over a mesh axis ``sweep``, each device vmapping its members; the
grid is padded with copies of its last member to a multiple of N, and the copies dropped).
Grid names are fields of :class:`remap_jax.config.SACHParams`.  Members do not interact, so a member that diverges to
NaN only marks its own row ``diverged``; the others go on and are reported as usual.

Writes ``OUT/sweep.json`` (one row per member: its hyperparameters, seed, final evaluation
return and tracking error, status) and ``OUT/sweep.md`` (the same table plus the mean and
std over seeds per grid point), with ``metrics.jsonl``, checkpoints and ``--resume`` as every
training program.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

# only the command line's modules here (no JAX): --help answers before JAX loads
from remap_jax.cli import main_guard, parse
from remap_jax.config import ALL_ENVS, sweep_preset


def main(argv: Sequence[str] | None = None) -> list[dict]:
    def add(p):
        p.add_argument("--env", default="simplified", choices=ALL_ENVS)

    run, cfg, _ = parse(argv, "sweep.py", lambda ns: sweep_preset(ns.preset, ns.env), add, checkpoints=True)
    from remap_jax.runs.sweep import train  # after the command line: JAX loads here

    return train(cfg, run.out, run.seed, run.resume, run.max_wall_s, run.resume_step)


if __name__ == "__main__":
    main_guard(main)
    sys.exit(0)
