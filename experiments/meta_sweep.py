"""A grid of meta-stage hyperparameters times seeds as one vmapped, jitted program.

    python experiments/meta_sweep.py --preset paper --out runs/meta_sweep \\
        --grid beta_kl=1e-3,1e-4 lambda_r=0.333,1 --seeds 2
    python experiments/meta_sweep.py --preset paper --out runs/meta_sweep_gmm --meta.dpmm.prior gmm --seeds 4

Every member (grid point x seed) is one lane of ``jax.vmap`` over
:func:`remap_jax.meta.make_meta`'s ``init`` and ``run_epochs``: one compile, and every jitted
chunk runs all members' epochs together. Several processes on one GPU only take turns on it
(``docs/results/gpu-paper-preset-the-prior-ablation.md``). ``--devices N`` spreads the members over N devices, as ``sweep.py``
does. Grid names are those of ``meta_train.py --hp`` (the loss weights of
:class:`remap_jax.config.MetaHParams` and ``dpmm_alpha``). The DPMM prior and every other config
field are static, so ``--meta.dpmm.prior`` takes one value per sweep. Seed ``s`` of the sweep
is ``meta_train.py --seed <--seed + s>``. Members do not interact: a member that diverges
(non-finite parameters, :func:`remap_jax.parallel.finite_members`) is marked ``diverged`` in the table, and the others go on as usual.

Writes ``OUT/sweep.json`` and ``OUT/sweep.md`` (per member: hyperparameters, seed, status,
decoder task accuracy, DPMM components and ARI, return, final tracking error and the latent's
target R² per task; per grid point the mean and std over seeds), ``metrics.jsonl`` (means over
the finite members), checkpoints and ``--resume``, and for every finite member
``OUT/members/<i>/`` holding its ``meta_module/``, ``eval.json`` and plots, as ``meta_train.py``
writes them.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

# only the command line's modules here (no JAX): --help answers before JAX loads
from remap_jax.cli import main_guard, parse
from remap_jax.config import meta_sweep_preset


def main(argv: Sequence[str] | None = None) -> list[dict]:
    run, cfg, _ = parse(argv, "meta_sweep.py", lambda ns: meta_sweep_preset(ns.preset), checkpoints=True)
    from remap_jax.runs.meta_sweep import train  # after the command line: JAX loads here

    return train(cfg, run.out, run.seed, run.resume, run.max_wall_s, run.resume_step)


if __name__ == "__main__":
    main_guard(main)
    sys.exit(0)
