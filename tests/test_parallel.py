"""Data parallelism (remap_jax.parallel): 4 virtual CPU devices against one device.

The multi-device checks run in one child interpreter started with
``XLA_FLAGS=--xla_force_host_platform_device_count=4`` (the device count is fixed when jax
starts); it prints one JSON object that the tests below read.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from remap_jax import parallel
from remap_jax.config import ConfigError, ParallelConfig

ROOT = Path(__file__).resolve().parent.parent

CHILD = textwrap.dedent(
    """
    import dataclasses, json, sys, tempfile
    import jax, jax.numpy as jnp, numpy as np
    from jax.flatten_util import ravel_pytree
    from remap_jax import parallel
    from remap_jax.config import ParallelConfig, SACConfig, env_config
    from remap_jax.hparams import SACHParams
    from remap_jax.env_train import make_env_train as make_train

    out = {"devices": len(jax.devices())}

    # 1. averaged shard gradients of a deterministic loss = the gradient on the global batch
    w = jax.random.normal(jax.random.PRNGKey(0), (5, 3))
    x, y = jax.random.normal(jax.random.PRNGKey(1), (64, 5)), jax.random.normal(jax.random.PRNGKey(2), (64, 3))
    loss = lambda w, x, y: jnp.mean((jnp.tanh(x @ w) - y) ** 2)
    g_global = jax.grad(loss)(w, x, y)
    for place in ("devices", "vmap"):
        cfg = ParallelConfig(data_shards=4, placement=place)
        g = parallel.map_shards(lambda w, x, y: parallel.mean(jax.grad(loss)(w, x, y), cfg), cfg, (False, True, True), False)
        out[f"grad_err_{place}"] = float(jnp.max(jnp.abs(jax.jit(g)(w, x, y) - g_global)))

    # 2. the SAC program: 4 shards on 4 devices against the same 4 shards on one device
    env = env_config("simplified", horizon=20)
    base = SACConfig(hidden=(16, 16), num_envs=8, batch_size=32, replay_size=512, prefill_steps=4, grad_updates_per_step=2,
                     normalize_observations=True)
    hp = SACHParams.default()
    runs = {}
    for place in ("devices", "vmap"):
        prog = make_train(env, base, parallel=ParallelConfig(data_shards=4, placement=place))
        st, m = jax.jit(lambda k: prog.train(k, hp, 2, 12))(jax.random.PRNGKey(3))
        runs[place] = (st, m)
        out[f"on_{place}"] = {"env_steps": int(st.env_steps), "episodes": int(st.episodes), "buffer": int(st.buffer.size),
                              "eval_return": np.asarray(m["eval_return"]).tolist(), "critic_loss": np.asarray(m["critic_loss"]).tolist()}
    (a, ma), (b, mb) = runs["devices"], runs["vmap"]
    # per leaf, the largest difference relative to the leaf's scale (at least 1): the running
    # statistics' sums reach the hundreds, where one float32 rounding is already 1e-4
    rel = jax.tree_util.tree_map(lambda x, y: float(jnp.max(jnp.abs(x - y)) / jnp.maximum(1.0, jnp.max(jnp.abs(x)))), a.agent, b.agent)
    worst = max(((v, jax.tree_util.keystr(p)) for p, v in jax.tree_util.tree_leaves_with_path(rel)), key=lambda t: t[0])
    out["agent_max_rel_diff"], out["agent_worst_leaf"] = worst
    out["buffer_max_diff"] = float(jnp.max(jnp.abs(a.buffer.data.obs - b.buffer.data.obs)))
    c = a.agent.obs_stats.count
    out["obs_count"] = int(c.hi) * 2**32 + int(c.lo)
    out["sharding"] = str(a.env_state.obs.sharding.spec)
    out["params_moved"] = float(jnp.max(jnp.abs(ravel_pytree(a.agent.actor_params)[0]
                                   - ravel_pytree(prog.agent.init(jax.random.split(jax.random.split(jax.random.PRNGKey(3))[0], 4)[0], hp).actor_params)[0])))

    # 3. the meta-knowledge program (smoke size): 4 shards on 4 devices against one device
    from remap_jax.config import meta_preset
    from remap_jax.hparams import MetaStageHParams
    from remap_jax.meta import make_meta
    meta = meta_preset("smoke")
    mhp = MetaStageHParams.default()
    metas = {}
    for place in ("devices", "vmap"):
        mcfg = dataclasses.replace(meta, parallel=ParallelConfig(data_shards=4, placement=place))
        mprog = make_meta(mcfg)
        mst, mm = jax.jit(mprog.run_epochs, static_argnums=2)(jax.jit(mprog.init)(jax.random.PRNGKey(4), mhp), mhp, 1)
        metas[place] = mst
        out[f"meta_{place}"] = {"env_steps": int(mst.env_steps), **{k: float(mm[k]) for k in ("episode_return", "rec_loss", "critic_loss", "components")}}
    ma, mb = metas["devices"], metas["vmap"]
    out["meta_max_diff"] = float(jnp.max(jnp.abs(ravel_pytree((ma.vae_params, ma.agent, ma.prior))[0] - ravel_pytree((mb.vae_params, mb.agent, mb.prior))[0])))

    # 4. a sweep spread over 4 devices against the same sweep vmapped on one
    import sweep
    argv = ["--preset", "smoke", "--env", "simplified", "--seeds", "1", "--grid", "lr_critic=1e-3,3e-4,1e-4"]
    with tempfile.TemporaryDirectory() as d:
        out["sweep_4"] = sweep.main([*argv, "--out", d + "/a", "--devices", "4"])
        out["sweep_1"] = sweep.main([*argv, "--out", d + "/b"])
    print("RESULT " + json.dumps(out))
    """
)


def _four_devices() -> dict:
    env = {**os.environ, "XLA_FLAGS": (os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=4").strip(),
           "JAX_PLATFORMS": "cpu", "PYTHONPATH": f"{ROOT}{os.pathsep}{ROOT / 'experiments'}"}  # fmt: skip
    proc = subprocess.run([sys.executable, "-c", CHILD], cwd=ROOT, env=env, capture_output=True, text=True, timeout=900)
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    assert proc.returncode == 0 and lines, f"multi-device child failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    return json.loads(lines[-1][len("RESULT ") :])


def test_four_devices_equal_one_device():
    """One test (one child interpreter, whichever xdist worker runs it) for all four checks."""
    r = _four_devices()
    assert r["devices"] == 4

    # averaged shard gradients = the gradient of the global batch
    assert r["grad_err_devices"] < 1e-6 and r["grad_err_vmap"] < 1e-6

    # SAC: same global envs and batch split 4 ways; 4 devices give the numbers of one device
    d, v = r["on_devices"], r["on_vmap"]
    assert d["env_steps"] == v["env_steps"] == 8 * (4 + 24)  # 8 envs x (4 prefill + 2 x 12 training) steps, counted globally
    assert d["buffer"] == v["buffer"] == 8 * 28 // 4  # rows per shard (each shard's block has the same fill)
    assert d["episodes"] == v["episodes"] == 8  # one 20-step episode per env so far
    assert r["obs_count"] == 8 * 28  # the running statistics saw every shard's observations
    np.testing.assert_allclose(d["eval_return"], v["eval_return"], rtol=1e-5)
    np.testing.assert_allclose(d["critic_loss"], v["critic_loss"], rtol=1e-5)
    assert r["agent_max_rel_diff"] < 1e-5, r["agent_worst_leaf"]
    assert r["buffer_max_diff"] < 1e-5
    assert r["params_moved"] > 1e-4  # it did train
    assert "data" in r["sharding"]  # the env batch stayed split over the mesh

    # meta-knowledge (smoke size)
    d, v = r["meta_devices"], r["meta_vmap"]
    assert d["env_steps"] == v["env_steps"] == 4 * 32 * 2  # prefill episode + one epoch, 4 envs x 32 steps, counted globally
    for k in ("episode_return", "rec_loss", "critic_loss", "components"):
        np.testing.assert_allclose(d[k], v[k], rtol=1e-5, err_msg=k)
    assert r["meta_max_diff"] < 1e-4

    # a sweep spread over 4 devices
    a, b = r["sweep_4"], r["sweep_1"]
    assert [m["lr_critic"] for m in a] == [m["lr_critic"] for m in b] == [1e-3, 3e-4, 1e-4]  # padding dropped
    np.testing.assert_allclose([m["eval_return"] for m in a], [m["eval_return"] for m in b], rtol=1e-5)


def test_too_many_shards_is_a_config_error():
    cfg = ParallelConfig(data_shards=len(jax.devices()) + 1)
    with pytest.raises(ConfigError, match=r"parallel\.data_shards"):
        parallel.map_shards(lambda x: x, cfg, (True,), True)


def test_vmap_placement_on_one_device_splits_and_joins():
    """Sharded leaves are split into contiguous blocks and joined back; replicated outputs
    are shard 0's copy; psum counts every shard."""
    cfg = ParallelConfig(data_shards=4, placement="vmap")
    x = jnp.arange(8.0)

    def per_shard(x, c):
        return x * 2 + c, parallel.total(jnp.sum(x), cfg), jnp.full(x.shape, jax.lax.axis_index(parallel.AXIS))

    fn = parallel.map_shards(per_shard, cfg, (True, False), (True, False, True))
    y, tot, idx = fn(x, 1.0)
    np.testing.assert_array_equal(y, 2 * np.arange(8.0) + 1)
    assert float(tot) == 28.0
    np.testing.assert_array_equal(idx, [0, 0, 1, 1, 2, 2, 3, 3])


def test_pad_members_repeats_the_last():
    t = {"a": jnp.array([1.0, 2.0, 3.0])}
    np.testing.assert_array_equal(parallel.pad_members(t, 4)["a"], [1.0, 2.0, 3.0, 3.0])
    with pytest.raises(ConfigError, match=r"sweep\.devices"):
        parallel.map_members(lambda x: x, 3, 2)


def test_finite_members_flags_the_member_with_a_non_finite_leaf():
    """Only floating leaves count, and one NaN or inf anywhere in a member marks it."""
    tree = {"w": jnp.ones((3, 2, 2)).at[1, 0, 1].set(jnp.nan), "b": jnp.zeros((3, 4)).at[2, 3].set(jnp.inf),
            "step": jnp.full((3,), -1, jnp.int32)}  # fmt: skip
    assert parallel.finite_members(tree, 3).tolist() == [True, False, False]
    assert parallel.finite_members({"w": jnp.ones((2, 5))}, 2).tolist() == [True, True]
