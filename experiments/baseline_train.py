"""Train one of the paper's baselines on a body, with the body's own observation and the task
reward ``-|target - Phi_u(s)|`` (task inference and control learned jointly on the body).

    python experiments/baseline_train.py --method pearl --agent halfcheetah --preset cpu --out runs/pearl_halfcheetah
    python experiments/baseline_train.py --method pearl --agent hopper --preset paper --out runs/pearl_hopper --resume
    python experiments/baseline_train.py --method rl2 --agent halfcheetah --preset cpu --out runs/rl2_halfcheetah --targets paper
    python experiments/baseline_train.py --method melts --agent walker2d --preset paper --out runs/melts_walker2d
    python experiments/baseline_train.py --method melts --agent halfcheetah --preset fast --seeds 2 --out runs/melts_halfcheetah

The methods: PEARL (:mod:`remap_jax.baselines.pearl`: a permutation-invariant product-of-Gaussians
context encoder, SAC on ``(s, z)``), RL2 (:mod:`remap_jax.baselines.rl2`: a GRU over
``(s, a, r, done)`` carried across the episodes of a trial, recurrent PPO), and CEMRL and MELTS
(:mod:`remap_jax.baselines.latent`: the meta stage's GRU encoder, decoder and mixture prior,
a Gaussian mixture of one component per task or the DPMM, trained on the body, SAC on
``(s, z)``).  The loop runs in jitted chunks,
writing ``metrics.jsonl`` / TensorBoard and a deterministic evaluation after each, an orbax
checkpoint every ``--checkpoint-every`` chunks and before ``--max-wall-s`` runs out, and
``result.json`` at the end; ``--resume`` continues from the newest checkpoint.  A finished run
is then scored as the deployment protocol scores ReMAP (``eval.json``: the same task and target
draws, ``--targets paper`` the paper's 12, seeds and episodes per task of ``--deploy.*``), for
``compare.py``.  ``--seeds N`` trains seeds ``--seed .. --seed + N - 1`` as one vmapped program
(metrics under ``seed<k>/``, each seed's ``eval.json`` in ``OUT/seed<k>/``, all seeds' records
pooled in ``OUT/eval.json``); on a GPU the env step of N seeds costs little more than one's, a body's
MJX step being latency-bound at the presets' 1024 envs.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

# only the command line's modules here (no JAX): --help and bad input answer before JAX loads
from remap_jax.cli import main_guard, parse, print_summary
from remap_jax.config import ALL_ENVS, BASELINE_METHODS, baseline_preset


def main(argv: Sequence[str] | None = None) -> dict:
    def add(p):
        p.add_argument("--method", default="pearl", choices=BASELINE_METHODS)
        p.add_argument("--agent", default="halfcheetah", choices=ALL_ENVS, help="the body (or the simplified agent) it trains on")
        p.add_argument(
            "--targets", nargs="+", default=None, help="the scoring's targets: 'paper' (its 12) or 4 k numbers (default: sampled)"
        )

    run, cfg, ns = parse(argv, "baseline_train.py", lambda ns: baseline_preset(ns.preset, ns.method, ns.agent), add, checkpoints=True)
    from remap_jax.runs.baseline_train import train  # after the command line: JAX loads here
    from remap_jax.runs.deploy_eval import parse_targets

    result = train(cfg, run.out, run.seed, run.resume, run.max_wall_s, run.resume_step, parse_targets(ns.targets))
    err = result.get("eval_tracking_error")
    shown = {k: v for k, v in result.items() if k not in ("eval", "eval_tracking_error")}
    if err:
        shown["eval_tracking_error_final"] = err[-1]
    if "eval" in result:
        shown |= {k: result["eval"][k] for k in ("goal_mse_mean", "goal_mse_final", "vel_mse_mean", "vel_mse_first10", "vel_mse_final")}
    print_summary("baseline_train.py", {**shown, "of_steps": cfg.total_steps}, run.out)
    return result


if __name__ == "__main__":
    main_guard(main)
    sys.exit(0)
