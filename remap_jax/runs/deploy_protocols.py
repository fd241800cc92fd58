"""Deployment protocols side by side on one body, as ``experiments/deploy_protocols.py`` runs
them: the rows (:func:`rows_of`), each a deployment (:func:`remap_jax.runs.deploy_eval.deploy`)
read back when finished with the same modules, ``protocols.json`` and the table."""

from __future__ import annotations

import json
from pathlib import Path

from remap_jax.config import LEAKS, DeployConfig, protocol_config
from remap_jax.paper import EVAL_METRICS, PAPER_HALFCHEETAH, PAPER_TARGETS
from remap_jax.report import markdown_table, results_page, update_markdown_section, write_json
from remap_jax.runs import deploy_eval as deploy_run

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


def compare_protocols(rows: dict[str, tuple[DeployConfig, bool]], agent: str, meta: str, low: str, out: Path, seed: int,
                      preset: str, docs: bool = False) -> dict:  # fmt: skip
    """Deploy every row of ``rows`` (name -> (deploy config, on the paper's targets)) into
    ``out/<row>/``, reading a finished one back (refused when made with other modules), then
    write ``out/<agent>/protocols.json`` and ``protocols.md`` (with ``docs``, also the page
    :func:`docs_page` of ``docs/results/``)."""
    # every row already there was made with these modules (checked before anything runs)
    identity = deploy_run.module_identity(meta, low)
    for name in rows:
        saved = out / slug(name) / agent
        if saved.exists() and not deploy_run.check_identity(saved, identity, f"row {name!r}"):
            print(f"row {name!r}: {saved} records no module fingerprints (made before they were recorded); read as made with "
                  f"these modules, by its env steps", flush=True)  # fmt: skip
    results = {}
    for name, (cfg, paper_targets) in rows.items():
        mode = "inferred" if cfg.protocol == "strict" else "task"
        done = out / slug(name) / agent / mode / "eval.json"
        if done.exists():
            results[name] = json.loads(done.read_text())
            continue
        print(f"== {name}", flush=True)
        row = out / slug(name)  # a row stopped before its eval.json goes on (deploy's --resume)
        res = deploy_run.deploy(cfg, agent, meta, low, row, (mode,), PAPER_TARGETS if paper_targets else None, seed,
                                resume=(row / agent / "config.json").exists())  # fmt: skip
        results[name] = res[mode]
    body_out = out / agent
    body_out.mkdir(parents=True, exist_ok=True)
    write_json(body_out / "protocols.json", {"agent": agent, "preset": preset, "seed": seed, "meta": meta, "low": low,
                                             "rows": {n: {k: results[n][k] for k in (*METRICS, *(m + "_std" for m in METRICS))}
                                                      | {"protocol": results[n]["protocol"], "leaks": results[n]["leaks"],
                                                         "targets_given": results[n]["targets_given"]} for n in results}})  # fmt: skip
    first = next(iter(results.values()))
    caption = (f"`experiments/deploy_protocols.py --agent {agent} --preset {preset}` on {first['device']}: "
               f"{first['seeds']} seeds x {first['episodes_per_task']} episodes per task, {first['horizon']} high-level steps, "
               f"seed {seed}; mean +- std over seeds.\n\n")  # fmt: skip
    md = caption + table(agent, results)
    (body_out / "protocols.md").write_text(md + "\n")
    if docs:
        title = f"Deployment protocols, {agent}, `{preset}` deploy preset"
        update_markdown_section(docs_page(agent, preset), title, md, title=title)
    print(md)
    return results


def docs_page(agent: str, preset: str) -> Path:
    """The ``docs/results/`` page that ``--docs`` writes the table into."""
    return results_page(f"deployment-protocols-{agent}-{preset}-deploy-preset")
