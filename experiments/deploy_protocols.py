"""Deployment protocols side by side on one body: what the paper's numbers rest on.

    python experiments/deploy_protocols.py --agent halfcheetah --meta checkpoints/meta --low checkpoints/halfcheetah \\
        --preset cpu --out runs/protocols

Runs :func:`remap_jax.runs.deploy_eval.deploy` once per row, each into ``OUT/<agent>/<row>/`` (its
``eval.json`` and figures), then writes ``OUT/<agent>/protocols.json`` and the table
``OUT/<agent>/protocols.md`` (and, with ``--docs``, into ``docs/results.md``):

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

import json
import sys
from collections.abc import Sequence
from pathlib import Path

from remap_jax.cli import add_docs_flags, main_guard, parse
from remap_jax.config import BODIES, LEAKS, ConfigError, DeployConfig, deploy_preset, protocol_config
from remap_jax.paper import EVAL_METRICS, PAPER_HALFCHEETAH, PAPER_TARGETS
from remap_jax.report import markdown_table, update_markdown_section, write_json

DOCS = Path(__file__).resolve().parent.parent / "docs" / "results.md"
METRICS = EVAL_METRICS


def rows_of(base: DeployConfig) -> dict[str, tuple[DeployConfig, bool]]:
    """Row name -> (its deploy config, on the paper's targets)."""
    protocols = ("paper_text", "authors", "strict")
    # the rows on the paper's targets first: one compiled program serves them all
    rows = {f"{p}, paper's targets": (protocol_config(base, p), True) for p in protocols}
    rows |= {f"authors: {leak} only, paper's targets": (protocol_config(base, "authors", [leak]), True) for leak in LEAKS}
    return rows | {f"{p}, sampled": (protocol_config(base, p), False) for p in protocols}


def slug(name: str) -> str:
    return "".join(c if c.isalnum() else "_" for c in name).strip("_").replace("__", "_")


def table(agent: str, results: dict[str, dict]) -> str:
    """The markdown table of the rows (mean +- std over seeds)."""

    def cell(ev, k):
        return f"{ev[k]:.3g} +- {ev[k + '_std']:.2g}"

    t = []
    if agent == "halfcheetah":
        t.append({"row": "paper (its figure)", **{k: f"{PAPER_HALFCHEETAH[k]:g}" if k in PAPER_HALFCHEETAH else "" for k in METRICS}})
    for name, ev in results.items():
        t.append({"row": name, **{k: cell(ev, k) for k in METRICS}})
    header = {"row": "", **{k: k.replace("_", " ") for k in METRICS}}
    return markdown_table([{header[k]: r[k] for k in header} for r in t], list(header.values()))


def main(argv: Sequence[str] | None = None) -> dict:
    def add(p):
        p.add_argument("--agent", required=True, choices=BODIES)
        p.add_argument("--meta", required=True, help="meta_train run dir (or its meta_module/)")
        p.add_argument("--low", required=True, help="the body's controller run dir (or its controller/)")
        p.add_argument("--rows", nargs="+", default=None, help="a subset of the rows, by name")
        add_docs_flags(p, "docs/results.md")

    run, base, ns = parse(argv, "deploy_protocols.py", lambda ns: deploy_preset(ns.preset), add)
    rows = rows_of(base)
    if ns.rows is not None:
        unknown = [r for r in ns.rows if r not in rows]
        if unknown:
            raise ConfigError("rows", tuple(unknown), f"names among {list(rows)}")
        rows = {r: rows[r] for r in ns.rows}
    from remap_jax.runs import deploy_eval as deploy_run  # after the command line: JAX loads here

    # every row already there was made with these modules (checked before anything runs)
    identity = deploy_run.module_identity(ns.meta, ns.low)
    for name in rows:
        saved = Path(run.out) / slug(name) / ns.agent
        if saved.exists() and not deploy_run.check_identity(saved, identity, f"row {name!r}"):
            print(f"row {name!r}: {saved} records no module fingerprints (made before they were recorded); read as made with "
                  f"these modules, by its env steps", flush=True)  # fmt: skip
    out = Path(run.out) / ns.agent
    results = {}
    for name, (cfg, paper_targets) in rows.items():
        mode = "inferred" if cfg.protocol == "strict" else "task"
        done = Path(run.out) / slug(name) / ns.agent / mode / "eval.json"
        if done.exists():
            results[name] = json.loads(done.read_text())
            continue
        print(f"== {name}", flush=True)
        row = Path(run.out) / slug(name)  # a row stopped before its eval.json goes on (deploy's --resume)
        res = deploy_run.deploy(cfg, ns.agent, ns.meta, ns.low, row, (mode,), PAPER_TARGETS if paper_targets else None, run.seed,
                     resume=(row / ns.agent / "config.json").exists())  # fmt: skip
        results[name] = res[mode]
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "protocols.json", {"agent": ns.agent, "preset": run.preset, "seed": run.seed, "meta": ns.meta, "low": ns.low,
                                        "rows": {n: {k: results[n][k] for k in (*METRICS, *(m + "_std" for m in METRICS))}
                                                 | {"protocol": results[n]["protocol"], "leaks": results[n]["leaks"],
                                                    "targets_given": results[n]["targets_given"]} for n in results}})  # fmt: skip
    first = next(iter(results.values()))
    caption = (f"`experiments/deploy_protocols.py --agent {ns.agent} --preset {run.preset}` on {first['device']}: "
               f"{first['seeds']} seeds x {first['episodes_per_task']} episodes per task, {first['horizon']} high-level steps, "
               f"seed {run.seed}; mean +- std over seeds.\n\n")  # fmt: skip
    md = caption + table(ns.agent, results)
    (out / "protocols.md").write_text(md + "\n")
    if ns.docs:
        update_markdown_section(DOCS, f"Deployment protocols, {ns.agent}, `{run.preset}` deploy preset", md)
    print(md)
    return results


if __name__ == "__main__":
    main_guard(main)
    sys.exit(0)
