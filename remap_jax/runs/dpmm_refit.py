"""The DPMM refit of a trained meta module's held-out latents under other priors, as
``experiments/dpmm_refit.py`` runs it (its docstring says what each row measures)."""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Sequence
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from sklearn.metrics import adjusted_rand_score

from remap_jax import dpmm
from remap_jax.config import ConfigError, DPMMConfig, MetaConfig, from_dict
from remap_jax.meta import load_module, make_meta, module_record
from remap_jax.report import markdown_table, write_json
from remap_jax.runs.meta_train import evaluate
from remap_jax.runs.runlog import device_name


def refit(cfg: DPMMConfig, z: np.ndarray, y: np.ndarray, points: int, subsamples: int, priors: Sequence[tuple[float, float]], seed: int) -> list[dict]:  # fmt: skip
    """One row per prior (see the module docstring)."""
    if points > len(z):
        raise ConfigError("--points", points, f"at most the {len(z)} held-out latents")
    rng = np.random.default_rng(seed)
    subsets = [rng.choice(len(z), points, replace=False) for _ in range(subsamples)]
    z_all = jnp.asarray(z, jnp.float32)
    rows = []
    for a0, sf in priors:
        c = dataclasses.replace(cfg, a0=a0, sF=sf)
        fit = jax.jit(lambda k, x, c=c: dpmm.fit(k, x, c))
        aris, comps, fit_elbo, task_elbo = [], [], [], []
        for s, sub in enumerate(subsets):
            state, info = fit(jax.random.PRNGKey(seed + s), z_all[sub])
            aris.append(float(adjusted_rand_score(y, np.asarray(dpmm.predict(state, z_all)))))
            comps.append(int(dpmm.n_effective(state)))
            fit_elbo.append(float(info["elbo"]))
            task_elbo.append(float(dpmm.partition_elbo(state, z_all[sub], jnp.asarray(y[sub]))))
        rows.append({"a0": a0, "sF": sf, "b0": a0 * sf, "points": points, "ari": aris, "ari_mean": float(np.mean(aris)),
                     "components": comps, "fit_elbo": fit_elbo, "task_split_elbo": task_elbo})  # fmt: skip
        print(json.dumps(rows[-1]), flush=True)
    return rows


def table(rows: list[dict]) -> str:
    t = [{"a0": f"{r['a0']:g}", "sF": f"{r['sF']:g}", "b0 = a0 sF": f"{r['b0']:g}", "points": r["points"],
          "ARI per subset": " / ".join(f"{a:.2f}" for a in r["ari"]), "ARI mean": f"{r['ari_mean']:.2f}",
          "components": " / ".join(map(str, r["components"])),
          "fit ELBO (mean)": f"{np.mean(r['fit_elbo']):,.0f}", "task-split ELBO (mean)": f"{np.mean(r['task_split_elbo']):,.0f}",
          "fit wins": sum(f > t for f, t in zip(r["fit_elbo"], r["task_split_elbo"], strict=True))} for r in rows]  # fmt: skip
    return markdown_table(t, list(t[0]))


def run(meta: str, out: Path, points: int, subsamples: int, priors: Sequence[tuple[float, float]], seed: int = 0) -> list[dict]:
    """The module ``meta``'s held-out latents refitted under each prior; ``OUT/dpmm_refit.json``
    and ``.md``."""
    meta_dir, record = module_record(meta)  # clear errors for a missing or unreadable module
    cfg = from_dict(MetaConfig, record["config"])
    module = load_module(meta_dir, cfg)
    prog = make_meta(cfg)
    ev = evaluate(prog, cfg, module, jax.random.PRNGKey(seed + 1_000))
    print(f"device: {device_name()}; {len(ev['z'])} held-out latents of {meta_dir}; module's own ARI {ev['summary']['dpmm_ari']:.3f}")
    rows = refit(cfg.dpmm, np.asarray(ev["z"]), np.asarray(ev["y"]), points, subsamples, priors, seed)
    out.mkdir(parents=True, exist_ok=True)
    write_json(
        out / "dpmm_refit.json", {"meta": str(meta_dir), "held_out": len(ev["z"]), "module_ari": ev["summary"]["dpmm_ari"], "rows": rows}
    )
    md = table(rows)
    (out / "dpmm_refit.md").write_text(md + "\n")
    print(md)
    return rows
