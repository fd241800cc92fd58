"""Deployment protocols side by side on one body: what the paper's numbers rest on.

    python experiments/deploy_protocols.py --agent halfcheetah --meta checkpoints/meta --low checkpoints/halfcheetah \\
        --preset cpu --out runs/protocols

Runs :func:`remap_jax.runs.deploy_eval.deploy` once per row, each into ``OUT/<agent>/<row>/`` (its
``eval.json`` and figures), then writes ``OUT/<agent>/protocols.json`` and the table
``OUT/<agent>/protocols.md`` (and, with ``--docs``, into its page of ``docs/results/``):

* the paper's own numbers (HalfCheetah only);
* ``paper_text``, ``authors`` (all of its leaks) and ``strict`` (the inferred target), each on
  the paper's 12 targets (:data:`remap_jax.paper.PAPER_TARGETS`) and on targets sampled from
  the task ranges;
* the per-point ablation: ``authors`` with one leak at a time, on the paper's targets.

The protocols are data of one compiled program (:func:`remap_jax.deploy.leak_switches`), so
the rows compile twice in all: once for the paper's targets, once for sampled ones.

Every row uses the preset's deploy config (seeds, episodes, adaptation) and the same seed;
the scalars are means over the seeds with their spread (std over seeds).  ``--rows`` picks a
subset (names as in the table); a row whose ``eval.json`` exists is read, not rerun, so an
interrupted comparison goes on where it stopped, but only when it was made with the same
modules (``remap_jax.runs.deploy_eval.check_identity``: the folders' fingerprints, or their
env steps for a row from before they were recorded); a row of other modules is refused.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path

# only the command line's modules here (no JAX): --help answers before JAX loads
from remap_jax.cli import add_docs_flags, main_guard, parse
from remap_jax.config import BODIES, ConfigError, deploy_preset


def main(argv: Sequence[str] | None = None) -> dict:
    def add(p):
        p.add_argument("--agent", required=True, choices=BODIES)
        p.add_argument("--meta", required=True, help="meta_train run dir (or its meta_module/)")
        p.add_argument("--low", required=True, help="the body's controller run dir (or its controller/)")
        p.add_argument("--rows", nargs="+", default=None, help="a subset of the rows, by name")
        add_docs_flags(p, "docs/results/deployment-protocols-<agent>-<preset>-deploy-preset.md")

    run, base, ns = parse(argv, "deploy_protocols.py", lambda ns: deploy_preset(ns.preset), add)
    from remap_jax.runs.deploy_protocols import compare_protocols, rows_of  # after the command line: JAX loads here

    rows = rows_of(base)
    if ns.rows is not None:
        unknown = [r for r in ns.rows if r not in rows]
        if unknown:
            raise ConfigError("rows", tuple(unknown), f"names among {list(rows)}")
        rows = {r: rows[r] for r in ns.rows}
    return compare_protocols(rows, ns.agent, ns.meta, ns.low, Path(run.out), run.seed, run.preset, ns.docs)


if __name__ == "__main__":
    main_guard(main)
    sys.exit(0)
