"""The DPMM's variational fit beside scikit-learn's BayesianGaussianMixture on the same mixtures,
as ``experiments/bench_dpmm.py`` runs it."""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax
import numpy as np
from sklearn.metrics import adjusted_rand_score
from sklearn.mixture import BayesianGaussianMixture

from remap_jax import dpmm
from remap_jax.cli import RunArgs
from remap_jax.config import DPMMConfig
from remap_jax.hparams import DPMMHParams
from remap_jax.report import BENCHMARKS, markdown_table, update_markdown_section, write_json
from remap_jax.runs.runlog import device_name

# (N, D, K) per preset
GRIDS = {
    "smoke": [(4096, 4, 4)],
    "cpu": [(4096, 4, 4), (65536, 4, 4), (65536, 8, 4), (65536, 8, 8), (1048576, 4, 4), (1048576, 8, 8)],
    "paper": [(4096, 4, 4), (65536, 4, 4), (65536, 8, 4), (65536, 8, 8), (1048576, 4, 4), (1048576, 8, 8), (4194304, 8, 8)],
}
DOCS = BENCHMARKS
COLUMNS = [
    "N",
    "D",
    "K_true",
    "ours_ms_per_iter",
    "sk_ms_per_iter",
    "speedup_per_iter",
    "ours_fit_s",
    "sk_fit_s",
    "ours_ari",
    "sk_ari",
    "ours_K",
    "sk_K",
    "ours_iters",
    "sk_iters",
]


def mixture(n: int, d: int, k: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """K diagonal Gaussians with unequal sizes (proportional to 1/(i+1)) and spreads."""
    rng = np.random.default_rng(seed)
    w = 1.0 / np.arange(1, k + 1)
    sizes = np.floor(w / w.sum() * n).astype(int)
    sizes[0] += n - sizes.sum()
    centers = rng.normal(0.0, 4.0 * np.sqrt(k), (k, d))
    sds = rng.uniform(0.5, 1.5, (k, d))
    x = np.concatenate([rng.normal(c, s, (m, d)) for c, s, m in zip(centers, sds, sizes, strict=True)]).astype(np.float32)
    y = np.repeat(np.arange(k), sizes)
    perm = rng.permutation(n)
    return x[perm], y[perm]


def bench_one(n: int, d: int, k: int, k_max: int, seed: int, sklearn: bool = True) -> dict:
    x, y = mixture(n, d, k, seed)
    cfg = DPMMConfig(prior="dpmm", k_max=k_max, num_batches=max(1, n // 65536), max_iters=100, tol=1e-6)
    key = jax.random.PRNGKey(seed)
    # ours, whole fit (compile once on the same shapes, then time)
    jax.block_until_ready(dpmm.fit(key, x, cfg)[1])
    t0 = time.perf_counter()
    st, info = dpmm.fit(key, x, cfg)
    jax.block_until_ready(info)
    ours_fit = time.perf_counter() - t0
    ours_ari = adjusted_rand_score(y, np.asarray(dpmm.predict(st, x)))
    # ours, one plain MemoVB pass
    xs, ws = dpmm._prepare(st, x)
    one_pass = jax.jit(dpmm.memo_pass)
    jax.block_until_ready(one_pass(st, xs, ws).stats)
    reps = 5
    t0 = time.perf_counter()
    s2 = st
    for _ in range(reps):
        s2 = one_pass(s2, xs, ws)
    jax.block_until_ready(s2.stats)
    ours_iter = (time.perf_counter() - t0) / reps
    row = {
        "N": n,
        "D": d,
        "K_true": k,
        "K_max": k_max,
        "ours_ms_per_iter": 1e3 * ours_iter,
        "ours_fit_s": ours_fit,
        "ours_ari": ours_ari,
        "ours_K": int(info["n_effective"]),
        "ours_iters": int(info["iterations"]),
        "ours_births": int(info["births_accepted"]),
        "ours_merges": int(info["merges_accepted"]),
        "device": device_name(),
    }
    if not sklearn:
        return row
    sk = BayesianGaussianMixture(
        n_components=k_max,
        weight_concentration_prior_type="dirichlet_process",
        weight_concentration_prior=float(DPMMHParams.default().alpha),
        covariance_type="diag",
        max_iter=300,
        tol=1e-3,
        random_state=seed,
    )
    t0 = time.perf_counter()
    sk.fit(x)
    sk_fit = time.perf_counter() - t0
    sk_labels = sk.predict(x)
    sk_k = int(np.sum(np.bincount(sk_labels, minlength=k_max) >= 1))
    # one VI iteration of scikit-learn = its E step plus its M step on all the data
    t0 = time.perf_counter()
    for _ in range(3):
        _, log_resp = sk._e_step(x)
        sk._m_step(x, log_resp)
    sk_iter = (time.perf_counter() - t0) / 3
    row.update(
        sk_ms_per_iter=1e3 * sk_iter,
        speedup_per_iter=sk_iter / ours_iter,
        sk_fit_s=sk_fit,
        sk_ari=adjusted_rand_score(y, sk_labels),
        sk_K=sk_k,
        sk_iters=int(sk.n_iter_),
    )
    return row


def write_docs(rows: list[dict], preset: str) -> str:
    table = markdown_table(rows, COLUMNS)
    dev = rows[0]["device"]
    update_markdown_section(
        DOCS,
        f"bench_dpmm {dev} {preset}",
        f"### DPMM vs scikit-learn, {dev} (`experiments/bench_dpmm.py --preset {preset}`)\n\n{table}\n",
        title="Benchmarks",
    )
    return table


def run(args: RunArgs, ns: argparse.Namespace) -> list[dict]:
    """The benchmark once its command line is read (``args``: the common flags, ``ns``: its own)."""
    if ns.docs_from:
        rows = json.loads(Path(ns.docs_from).read_text())
        print(write_docs(rows, args.preset))
        return rows
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for n, d, k in GRIDS[args.preset]:
        if ns.max_n is not None and n > ns.max_n:
            continue
        rows.append(bench_one(n, d, k, ns.k_max, args.seed, sklearn=ns.sklearn_max_n is None or n <= ns.sklearn_max_n))
        r = rows[-1]
        line = f"N={n:8d} D={d} K={k}: ours {r['ours_ms_per_iter']:8.2f} ms/iter (ARI {r['ours_ari']:.3f}, K {r['ours_K']}, fit {r['ours_fit_s']:.2f} s)"
        if "sk_ari" in r:
            line += f", sklearn {r['sk_ms_per_iter']:8.2f} ms/iter (ARI {r['sk_ari']:.3f}, K {r['sk_K']}, fit {r['sk_fit_s']:.2f} s): x{r['speedup_per_iter']:.1f}"
        print(line, flush=True)
        write_json(out / "bench_dpmm.json", rows)
    print(markdown_table(rows, COLUMNS))
    if ns.docs:
        write_docs(rows, args.preset)
    return rows
