"""Train SAC alone on any registered env, with its task reward or the standard forward reward.

    python experiments/sac_train.py --env simplified --preset cpu --out runs/sac_simplified
    python experiments/sac_train.py --env halfcheetah --reward forward --preset paper --out runs/sac_cheetah --resume
    python experiments/sac_train.py --env hopper --preset cpu --out runs/sac_hopper --hp gamma=0.97 tau=0.01 lr_critic=1e-3

The loop is :func:`remap_jax.env_train.make_env_train`; this driver runs it in jitted chunks,
writing ``metrics.jsonl`` / TensorBoard after each, an orbax checkpoint every
``--checkpoint-every`` chunks and before ``--max-wall-s`` runs out, and resumes from the newest
checkpoint with ``--resume``.  ``--hp`` sets the SAC hyperparameters (:class:`SACHParams`,
each inside its range, :data:`remap_jax.config.HP_RANGES`); a resume must give the same ones.
Prints a summary line at the end.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

# only the command line's modules here (no JAX): --help and bad input answer before JAX loads
from remap_jax.cli import main_guard, parse, parse_hparams, print_summary
from remap_jax.config import ALL_ENVS, ENV_REWARDS, SAC_HP_NAMES, ConfigError, sac_run_preset


def main(argv: Sequence[str] | None = None) -> dict:
    def add(p):
        p.add_argument("--env", default="simplified", choices=ALL_ENVS)
        p.add_argument("--reward", default="task", choices=ENV_REWARDS, help="task reward or brax's forward-running reward")
        p.add_argument("--hp", nargs="+", default=[], metavar="NAME=VALUE", help=f"SAC hyperparameters, names {SAC_HP_NAMES}")

    run, cfg, ns = parse(argv, "sac_train.py", lambda ns: sac_run_preset(ns.preset, ns.env, ns.reward), add, checkpoints=True)
    given = parse_hparams(ns.hp, SAC_HP_NAMES)
    if cfg.total_steps % cfg.chunk_steps:
        raise ConfigError("total_steps", cfg.total_steps, f"a multiple of chunk_steps={cfg.chunk_steps}")
    from remap_jax.runs.sac_train import train  # after the command line: JAX loads here

    result = train(cfg, run.out, run.seed, run.resume, run.max_wall_s, given, run.resume_step)
    err = result["eval_tracking_error"]
    print_summary("sac_train.py", {**result, "of_steps": cfg.total_steps, "eval_tracking_error_final": err[-1] if err else None}, run.out)
    return result


if __name__ == "__main__":
    main_guard(main)
    sys.exit(0)
