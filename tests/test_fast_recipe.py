"""The `fast` recipe's programs: command reports, compact controllers, a group of bodies x seeds
that is killed from outside and goes on from its exported controllers, the member kept on
validation commands, ``eval_controller.py`` and ``select_controller.py``."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from remap_jax.config import ConfigError, LowLevelConfig, from_dict, low_level_preset
from remap_jax.hparams import SACHParams
from remap_jax.low_level import (
    TEST_COMMANDS,
    VALIDATION_COMMANDS,
    command_report,
    command_schedule,
    controller_record,
    from_compact,
    load_controller,
    parse_command,
    save_compact_controller,
)
from remap_jax.runs import bench_recipes as bench_recipes_run
from remap_jax.sac.agent import make_agent

ROOT = Path(__file__).resolve().parent.parent


def test_command_schedule_and_report_by_hand():
    cmds = (("goal_forward", 3.0), ("velocity_backward", -2.0))
    held = command_schedule(cmds, episodes=2, steps=200)
    np.testing.assert_array_equal(held.task_ids[:, 0], [0, 0, 3, 3])
    np.testing.assert_allclose(held.targets[:, 0], [3.0, 3.0, -2.0, -2.0])
    # a rollout of 200 steps: the goal episodes sit 0.5 m short for 100 steps, then 0.1 m; the
    # velocity episodes are 0.2 m/s off throughout, one of them falls at step 150
    steps = 200
    tgt = np.tile(np.asarray(held.targets[:, 0]), (steps, 1))
    q = tgt.copy()
    q[:100, :2] -= 0.5
    q[100:, :2] -= 0.1
    q[:, 2:] += 0.2
    alive = np.ones((steps, 4))
    alive[150:, 3] = 0.0
    ch = np.tile(np.asarray(held.task_ids[:, 0]), (steps, 1))
    rep = command_report({"quantity": q, "target": tgt, "alive": alive, "channel": ch}, cmds, episodes=2)
    g, v = rep["commands"]["goal_forward=3"], rep["commands"]["velocity_backward=-2"]
    assert g["abs_error_mean"] == pytest.approx(0.3) and g["abs_error_last100"] == pytest.approx(0.1) and g["fall_rate"] == 0.0
    assert v["abs_error_mean"] == pytest.approx(0.2) and v["abs_error_last100"] == pytest.approx(0.2) and v["fall_rate"] == 0.5
    assert rep["within_tolerance"] and rep["score"] == pytest.approx((0.1 / 0.15 + 0.2 / 0.25) / 2 + 10 * 0.25)
    # switching: every env cycles through the commands from its own, one per 50 steps
    sw = command_schedule(cmds, episodes=1, steps=200, switch_every=50)
    np.testing.assert_array_equal(sw.starts, [0, 50, 100, 150])
    np.testing.assert_array_equal(sw.task_ids, [[0, 3, 0, 3], [3, 0, 3, 0]])
    for bad in ("goal_forward=-3", "velocity_backward=2", "jump=1", "goal_forward=x", "goal_forward"):
        with pytest.raises(ConfigError, match="commands"):
            parse_command(bad)
    assert {n for n, _ in VALIDATION_COMMANDS + TEST_COMMANDS} == {"goal_forward", "goal_backward", "velocity_forward", "velocity_backward"}
    assert not set(VALIDATION_COMMANDS) & set(TEST_COMMANDS)  # members are never chosen on the test commands


def test_a_non_finite_controller_is_refused_and_the_saved_one_is_kept(tmp_path):
    """``save_controller`` and ``save_compact_controller`` refuse a learner with a NaN in any of
    its saved parts (DivergedError naming the leaf) before writing: the controller exported
    there before stays as it was, and loads."""
    from remap_jax.errors import DivergedError
    from remap_jax.low_level import save_controller

    cfg = low_level_preset("smoke", "hopper")
    agent = make_agent(16, 3, cfg.sac)
    good = agent.init(jax.random.PRNGKey(0), SACHParams.default())
    kernel = good.actor_params["params"]["MLP_0"]["Dense_0"]["kernel"]
    bad = good._replace(actor_params=jax.tree_util.tree_map(lambda x: x, good.actor_params))
    bad.actor_params["params"]["MLP_0"]["Dense_0"]["kernel"] = kernel.at[0, 0].set(jnp.nan)
    obs = jax.random.normal(jax.random.PRNGKey(2), (8, 16))
    for save in (save_controller, save_compact_controller):
        d = tmp_path / save.__name__
        save(d, cfg, good, env_steps=5, epochs=1, obs_size=16, act_size=3)
        before = {p.relative_to(d): p.read_bytes() for p in sorted(d.rglob("*")) if p.is_file()}
        with pytest.raises(DivergedError, match=r"Dense_0.*kernel.*1 non-finite"):
            save(d, cfg, bad, env_steps=9, epochs=2, obs_size=16, act_size=3)
        assert {p.relative_to(d): p.read_bytes() for p in sorted(d.rglob("*")) if p.is_file()} == before
        np.testing.assert_array_equal(agent.act_deterministic(load_controller(d, cfg, 16, 3), obs), agent.act_deterministic(good, obs))


def test_compact_controller_round_trip(tmp_path):
    cfg = low_level_preset("smoke", "hopper")
    agent = make_agent(16, 3, cfg.sac)
    state = agent.observe(agent.init(jax.random.PRNGKey(0), SACHParams.default()), 2.0 + jax.random.normal(jax.random.PRNGKey(1), (64, 16)))
    save_compact_controller(tmp_path / "full", cfg, state, env_steps=5, epochs=1, obs_size=16, act_size=3)
    save_compact_controller(tmp_path / "actor", cfg, state, with_critic=False, env_steps=5, epochs=1, obs_size=16, act_size=3)
    obs, act = jax.random.normal(jax.random.PRNGKey(2), (8, 16)), jnp.zeros((8, 3))
    full, small = load_controller(tmp_path / "full", cfg, 16, 3), load_controller(tmp_path / "actor", cfg, 16, 3)
    for got in (full, small):
        np.testing.assert_array_equal(agent.act_deterministic(got, obs), agent.act_deterministic(state, obs))
        np.testing.assert_array_equal(got.obs_stats.mean, state.obs_stats.mean)
    q = agent.critic.apply(full.critic_params, obs, act)
    np.testing.assert_array_equal(q, agent.critic.apply(state.critic_params, obs, act))
    np.testing.assert_array_equal(agent.critic.apply(full.target_params, obs, act), q)  # targets start at the critics
    assert int(full.grad_steps) == int(state.grad_steps)
    # the CLI compacts a compact controller further (actor only), never the other way
    import compact_controller

    compact_controller.main(["--low", str(tmp_path / "full"), "--out", str(tmp_path / "again"), "--no-critic"])
    again = load_controller(tmp_path / "again", cfg, 16, 3)
    np.testing.assert_array_equal(agent.act_deterministic(again, obs), agent.act_deterministic(state, obs))
    record = json.loads((tmp_path / "again" / "controller.json").read_text())
    assert record["with_critic"] is False and record["compacted_from"] == str(tmp_path / "full") and record["env_steps"] == 5
    with pytest.raises(ConfigError, match="no critics"):
        compact_controller.main(["--low", str(tmp_path / "again"), "--out", str(tmp_path / "back")])
    assert not (tmp_path / "back").exists()
    with np.load(tmp_path / "full" / "compact.npz") as z:
        arrays = dict(z)
    arrays[next(k for k in arrays if "actor_params" in k)] = np.zeros((3, 3))
    with pytest.raises(ValueError, match="has shape"):
        from_compact(arrays, state, cfg)


def _wait_for(path: Path, proc: subprocess.Popen, timeout: float) -> None:
    t0 = time.time()
    while not path.exists():
        if proc.poll() is not None:
            raise AssertionError(f"the detached run ended (rc {proc.returncode}) before writing {path}")
        if time.time() - t0 > timeout:
            raise AssertionError(f"no {path} after {timeout} s")
        time.sleep(1.0)


@pytest.mark.xdist_group("hopper")
def test_detached_group_of_seeds_is_killed_goes_on_from_its_exports_and_keeps_a_member(tmp_path):
    """A group of 2 Hopper seeds at the `fast` preset (tiny networks and batches), started as a
    detached process, exports its members' controllers after each chunk; killed (SIGKILL), a new
    run goes on from that run dir (every member found there, its curriculum and counters), keeps
    the member with the better validation score and evaluates it; eval_controller.py then scores
    the kept controller and select_controller.py sets it against the killed run's exports."""
    import low_level_group

    small = ["--preset", "fast", "--sac.num-envs", "4", "--sac.batch-size", "16", "--sac.replay-size", "1024", "--sac.prefill-steps", "2",
             "--sac.grad-updates-per-step", "2", "--sac.hidden", "16", "16", "--sac.critic-hidden", "16", "16", "--chunk-steps", "5"]  # fmt: skip
    first = tmp_path / "first"
    # XLA_FLAGS (conftest's) are inherited; where the suite has a persistent compile cache
    # (REMAP_JAX_TEST_CACHE), the child compiles into it too
    env = {**os.environ, "PYTHONPATH": f"{ROOT}{os.pathsep}{ROOT / 'experiments'}"}
    if jax.config.jax_compilation_cache_dir:
        env |= {"JAX_COMPILATION_CACHE_DIR": jax.config.jax_compilation_cache_dir,
                "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "1", "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES": "0"}  # fmt: skip
    cmd = [sys.executable, str(ROOT / "experiments" / "low_level_group.py"), "--agents", "hopper", "--seeds", "2", *small,
           "--out", str(first), "--export-every", "1"]  # fmt: skip
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True)
    try:
        _wait_for(first / "hopper_s1" / "controller" / "controller.json", proc, timeout=600)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    assert proc.returncode == -signal.SIGKILL  # killed, not finished
    exported = {m: json.loads((first / m / "controller" / "controller.json").read_text()) for m in ("hopper_s0", "hopper_s1")}
    assert all(r["env_steps"] >= 4 * (2 + 5) for r in exported.values())

    with pytest.raises(ConfigError, match="seeds"):
        low_level_group.main(["--agents", "hopper", "--seeds", "0", *small, "--out", str(tmp_path / "bad")])
    assert not (tmp_path / "bad").exists()

    second = tmp_path / "second"
    budget = max(r["env_steps"] for r in exported.values()) + 4 * (2 + 10)
    # the continued run in a process of its own at XLA's default CPU optimization.  It once
    # diverged in about half the runs: a command channel that no episode had used yet had a
    # std of 1e-6, and its first command, normalised to about 1e6, sent the 16-wide learner to
    # NaN (docs/benchmarks.md, "The NaN of an unused channel"; the fast preset's obs_clip now
    # bounds it, and exports refuse a non-finite learner)
    fast_flags = " ".join(f for f in os.environ.get("XLA_FLAGS", "").split() if not f.startswith("--xla_backend_optimization_level"))
    cmd = [sys.executable, str(ROOT / "experiments" / "low_level_group.py"), "--agents", "hopper", "--seeds", "2", *small, "--out", str(second),
           "--continue-from", str(first), "--max-env-steps", str(budget), "--eval-steps", "30", "--eval-episodes", "1"]  # fmt: skip
    done = subprocess.run(cmd, env={**env, "XLA_FLAGS": fast_flags}, capture_output=True, text=True, timeout=900, check=False)
    assert done.returncode == 0, done.stderr[-3000:]
    # its result as main() returns it, from the lines it prints ("  bodies M: {...}", "  selected B: {...}")
    res = {"bodies": {}, "selected": {}}
    for line in done.stdout.splitlines():
        for kind in ("bodies", "selected"):
            if line.startswith(f"  {kind} "):
                name, _, js = line[len(kind) + 3 :].partition(": ")
                res[kind][name] = json.loads(js)
    for m, rec in exported.items():
        body = res["bodies"][m]
        came = json.loads((second / m / "continued_from.json").read_text())
        assert came["env_steps"] == rec["env_steps"] and body["finished"] and body["budget_reached"]
        rows = [json.loads(line) for line in (second / m / "metrics.jsonl").read_text().splitlines()]
        assert rows[0]["epoch"] >= rec["epochs"] and rows[-1]["env_steps"] == budget
    # the two seeds are different learners
    saved = {m: controller_record(second / m) for m in exported}
    a0, a1 = (load_controller(d, from_dict(LowLevelConfig, rec["config"]), 16, 3) for d, rec in saved.values())
    assert not np.allclose(np.asarray(a0.actor_params["params"]["MLP_0"]["Dense_0"]["kernel"]),
                           np.asarray(a1.actor_params["params"]["MLP_0"]["Dense_0"]["kernel"]))  # fmt: skip
    sel = json.loads((second / "hopper" / "selection.json").read_text())
    scores = {m: r["score"] for m, r in sel["validation"].items()}
    assert sel["kept"] == min(scores, key=scores.get) == res["selected"]["hopper"]["kept"]
    assert set(sel["validation"][sel["kept"]]["commands"]) == {f"{n}={t:g}" for n, t in VALIDATION_COMMANDS}
    test = json.loads((second / "hopper" / "test_commands.json").read_text())
    assert test["member"] == sel["kept"] and set(test["commands"]) == {f"{n}={t:g}" for n, t in TEST_COMMANDS}
    assert test["switching"]["switch_every"] == 30 // 4 and set(test["switching"]["commands"]) == set(test["commands"])
    assert json.loads((second / "hopper" / "eval_commands.json").read_text())["member"] == sel["kept"]

    import eval_controller

    out = tmp_path / "eval"
    # 5 commands x 2 episodes and 30 steps: the selection's rollout shape, so its compiled program serves
    cmds = ["goal_forward=2", "velocity_backward=-1", "goal_backward=-4", "velocity_forward=1.2", "goal_forward=6"]
    argv = ["--low", str(second / "hopper"), "--out", str(out), "--commands", *cmds, "--steps", "30", "--episodes", "2"]
    result = eval_controller.main(argv)
    saved = json.loads((out / "eval_commands.json").read_text())
    assert saved["commands"].keys() == set(cmds) == result["commands"].keys()
    assert saved["agent"] == "hopper" and (out / "command_tracking.png").stat().st_size > 0
    for row in saved["commands"].values():
        assert row["fall_rate"] == 1.0 or row["abs_error_mean"] >= 0.0
    with pytest.raises(ConfigError, match="overwritten"):
        eval_controller.main(argv)

    import select_controller

    # the killed run's exports beside the group's choice, given twice (as its run dir and as its
    # controller/ folder): one evaluation program for all four (their configs differ only in the
    # budget), the same keys, so the twice-given controller scores the same to the last bit
    kept = tmp_path / "kept"
    cands = [str(first / "hopper_s0"), f"late={first / 'hopper_s1' / 'controller'}", f"chosen={second / 'hopper'}",
             f"again={second / 'hopper' / 'controller'}"]  # fmt: skip
    argv = ["--candidates", *cands, "--out", str(kept), "--steps", "30", "--episodes", "1"]
    res = select_controller.main(argv)
    val = res["validation_score"]
    assert val["chosen"] == val["again"] and set(val) == {"hopper_s0", "late", "chosen", "again"}
    again = json.loads((kept / "selection.json").read_text())
    assert again["kept"] == res["kept"] == min(val, key=val.get)
    assert again["env_steps"]["late"] == exported["hopper_s1"]["env_steps"] and again["env_steps"]["chosen"] == budget
    assert set(again["validation"][again["kept"]]["commands"]) == {f"{n}={t:g}" for n, t in VALIDATION_COMMANDS}
    test = json.loads((kept / "test_commands.json").read_text())
    assert test["member"] == again["kept"] and test["score"] == pytest.approx(res["test"]["score"])
    sources = {"hopper_s0": first / "hopper_s0", "late": first / "hopper_s1", "chosen": second / "hopper", "again": second / "hopper"}
    src = sources[again["kept"]]
    d0, r0 = controller_record(src)
    d1, r1 = controller_record(kept)  # the kept folder loads as the candidate it copies
    b0, b1 = (load_controller(d, from_dict(LowLevelConfig, r["config"]), 16, 3) for d, r in ((d0, r0), (d1, r1)))
    assert r1["env_steps"] == r0["env_steps"]
    np.testing.assert_array_equal(np.asarray(b0.actor_params["params"]["MLP_0"]["Dense_0"]["kernel"]),
                                  np.asarray(b1.actor_params["params"]["MLP_0"]["Dense_0"]["kernel"]))  # fmt: skip
    with pytest.raises(ConfigError, match="overwritten"):
        select_controller.main(argv)
    with pytest.raises(ConfigError, match="twice"):
        select_controller.main(["--candidates", f"a={first / 'hopper_s0'}", f"a={first / 'hopper_s1'}", "--out", str(tmp_path / "kept2")])
    assert not (tmp_path / "kept2").exists()


@pytest.mark.xdist_group("hopper")
def test_bench_recipes_smoke_trains_each_recipe_for_its_seconds_and_scores_the_test_commands(tmp_path):
    import bench_recipes

    # the same recipe twice (each compiled program costs tens of seconds on the CI's CPU); the
    # rows are per recipe in the order given
    argv = ["--agents", "hopper", "--recipes", "smoke", "smoke", "--seconds", "8", "--evals", "2", "--eval-steps", "20",
            "--eval-episodes", "1", "--chunk-steps", "5", "--no-docs", "--out", str(tmp_path)]  # fmt: skip
    rows = bench_recipes.main(argv)
    assert [(r["agent"], r["recipe"]) for r in rows] == [("hopper", "smoke"), ("hopper", "smoke")]
    for r in rows:
        assert r["seconds"] >= 8 and len(r["evals"]) == 2 and r["evals"][0]["s"] < r["evals"][1]["s"]
        assert r["env_steps"] == r["curve"][-1]["env_steps"] > 0 and r["grad_steps"] > 0
        assert set(r["evals"][-1]["commands"]) == {f"{n}={t:g}" for n, t in TEST_COMMANDS}
        s = [c["s"] for c in r["curve"]]
        assert s == sorted(s)
    assert len(json.loads((tmp_path / "bench_recipes.json").read_text())) == 2
    assert (tmp_path / "recipes_hopper.png").stat().st_size > 0
    assert bench_recipes_run.table(rows).count("| hopper | smoke |") == 2
