"""Refit the DPMM of a saved meta-knowledge module on its own held-out latents under other priors.

    python experiments/dpmm_refit.py --meta checkpoints/meta --out runs/dpmm_refit \\
        [--points 2048] [--subsamples 4] [--priors 10:4 10:2 10:1]

The module's encoder gives the latents of fresh, deterministic episodes (the same evaluation
``meta_train.py`` ends with).  For each ``a0:sF`` in ``--priors`` the DPMM of the module's
config, with only ``a0`` and ``sF`` changed, is fitted from scratch on ``--subsamples`` random
subsets of ``--points`` latents (the size of the buffer the meta loop fits on) and then labels
*all* the held-out latents.  Reported per prior: the ARI of those labels against the four task
categories (each subset and their mean), the number of components, the fit's ELBO, and the ELBO
of the split by true task under the same prior (hard assignments, so a lower bound for that
split): when the fit's ELBO is the higher one while its ARI is low, the prior itself prefers
merging the tasks and no better search would separate them (``docs/results/dpmm-birth-targets-rotate-cpu-preset.md``, "DPMM birth
targets rotate").  The rows go to ``OUT/dpmm_refit.json`` and a markdown table to stdout and
``OUT/dpmm_refit.md``.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

# only the command line's modules here (no JAX): --help answers before JAX loads
from remap_jax.cli import main_guard, parse
from remap_jax.config import ConfigError
from remap_jax.errors import RunDirError


def parse_prior(text: str) -> tuple[float, float]:
    """``"a0:sF"`` -> ``(a0, sF)``, both > 0."""
    try:
        a0, sf = (float(v) for v in text.split(":"))
    except ValueError:
        raise ConfigError("--priors", text, "a0:sF, two numbers such as 10:4") from None
    if not (a0 > 0 and sf > 0):
        raise ConfigError("--priors", text, "a0 > 0 and sF > 0")
    return a0, sf


def main(argv: Sequence[str] | None = None) -> list[dict]:
    def add(p):
        p.add_argument("--meta", required=True, help="a meta_train.py run dir or its saved module")
        p.add_argument("--points", type=int, default=2048, help="latents per refit (the meta loop's buffer size)")
        p.add_argument("--subsamples", type=int, default=4)
        p.add_argument("--priors", nargs="+", default=["10:4", "10:2", "10:1"], help="a0:sF pairs")

    run, _, ns = parse(argv, "dpmm_refit.py", None, add)
    out = Path(run.out)
    if (out / "dpmm_refit.json").exists():
        raise RunDirError(f"{out} already holds a refit (dpmm_refit.json); choose another --out")
    priors = [parse_prior(p) for p in ns.priors]
    if ns.points < 2 or ns.subsamples < 1:
        raise ConfigError("--points/--subsamples", (ns.points, ns.subsamples), "points >= 2 and subsamples >= 1")
    from remap_jax.runs.dpmm_refit import run as refit_run  # after the command line: JAX loads here

    return refit_run(ns.meta, out, ns.points, ns.subsamples, priors, run.seed)


if __name__ == "__main__":
    main_guard(main)
