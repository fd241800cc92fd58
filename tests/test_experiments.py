"""Smoke runs of the experiment entry points, in-process (SPEC section 8)."""

import dataclasses
import json
import math
import re
import shutil
from pathlib import Path

import bench_envs  # experiments/ is on the path (pyproject: pytest pythonpath)
import numpy as np
import pipeline
import pytest

from remap_jax.checkpoint import CheckpointNotFoundError, ConfigMismatchError
from remap_jax.config import PRESET_X_OBSERVATION, ConfigError, low_level_preset
from remap_jax.report import markdown_table, update_markdown_section
from remap_jax.runs import low_level_group as group_run
from remap_jax.runs import low_level_train as low_run
from remap_jax.runs import pipeline as pipe
from remap_jax.runs.runlog import RunDirError


def test_bench_envs_smoke(tmp_path):
    argv = ["--preset", "smoke", "--out", str(tmp_path), "--envs", "simplified", "--no-docs", "--repeats", "1"]
    rows = bench_envs.main([*argv, "--variants", "wrapped", "raw", "always", "brax_wrap"])
    saved = json.loads((tmp_path / "bench_envs.json").read_text())
    assert saved == json.loads(json.dumps(rows))
    r = saved[0]
    assert {"env", "batch", "steps", "wrapped_steps_per_s", "raw_steps_per_s", "wrapped_restart_always_steps_per_s"} <= set(r)
    assert "brax_wrap_steps_per_s" not in r and "wrapped_fresh_reset_steps_per_s" not in r  # MJX bodies only; not asked for
    np.testing.assert_allclose(r["overhead_pct"], 100 * (r["raw_steps_per_s"] / r["wrapped_steps_per_s"] - 1))
    assert r["env"] == "simplified" and r["batch"] == 2 and r["steps"] == 5
    assert r["wrapped_steps_per_s"] > 0 and r["raw_steps_per_s"] > 0


def test_bench_baselines_repeats_a_part_and_shares_out_a_chunk():
    """``repeated``: a part that carries its state runs ``n`` times in a row (2 + 5 x 1), one
    that does not sums its outputs on the unchanged state (4 calls of 2 x 3); ``with_shares``: a
    context method's chunk is its loop steps, refits and evaluation (500 x 2 ms + 2 x 100 ms +
    800 ms = 2 s), each part's share of it by hand."""
    import jax
    import jax.numpy as jnp

    from remap_jax.runs.bench_baselines import repeated, with_shares

    key = jax.random.PRNGKey(0)
    assert float(jax.jit(repeated(lambda s, k: s + 1.0, 5, True))(jnp.float32(2.0), key)) == 7.0
    assert float(jax.jit(repeated(lambda s, k: 2.0 * s, 4, False))(jnp.float32(3.0), key)) == 24.0
    rows = [{"method": "melts", "part": p, "ms_per_call": ms, "per_chunk": n}
            for p, ms, n in (("posterior", 0.5, 500), ("loop_step", 2.0, 500), ("refit", 100.0, 2), ("evaluate", 800.0, 1))]  # fmt: skip
    shares = {r["part"]: r["share_of_chunk"] for r in with_shares(rows)}
    assert with_shares(rows)[0]["chunk_s_estimate"] == pytest.approx(2.0)
    assert shares == pytest.approx({"posterior": 0.125, "loop_step": 0.5, "refit": 0.1, "evaluate": 0.4})
    rl2_rows = [
        {"method": "rl2", "part": "rollout", "ms_per_call": 30.0, "per_chunk": 10},
        {"method": "rl2", "part": "update", "ms_per_call": 40.0, "per_chunk": 10},
    ]
    assert [r["share_of_chunk"] for r in with_shares(rl2_rows)] == pytest.approx([0.75, 1.0])


def test_bench_envs_rejects_unknown_env(tmp_path):
    with pytest.raises(ConfigError, match="envs"):
        bench_envs.main(["--preset", "smoke", "--out", str(tmp_path), "--envs", "humanoid", "--no-docs"])


def test_pipeline_stage_records_a_given_module_in_a_fresh_folder(tmp_path):
    """A stage whose module is given (``--train auto`` with checkpoints/) writes nothing else:
    its DONE.json must still land in a folder that does not exist yet, and a rerun skips it."""
    from rich.console import Console

    calls = []
    rec = pipe._stage(tmp_path, "meta", lambda: calls.append(1) or {"source": "checkpoints/meta", "trained": False}, Console())
    assert json.loads((tmp_path / "meta" / "DONE.json").read_text()) == rec and rec["trained"] is False and "wall_s" in rec
    assert pipe._stage(tmp_path, "meta", lambda: calls.append(1) or {}, Console()) == rec and calls == [1]


@pytest.mark.mjx
@pytest.mark.xdist_group("halfcheetah")
def test_pipeline_smoke_runs_and_skips_finished_stages(tmp_path, capsys, monkeypatch):
    """Every stage on the smoke preset (meta, low-level, deploy in both target modes, report);
    a second run skips them all and changes nothing; then a row of deploy_protocols.py on the
    pipeline's modules (the authors' protocol on the paper's targets)."""
    out = tmp_path / "pipe"
    argv = ["--preset", "smoke", "--out", str(out), "--agents", "halfcheetah", "--train", "all"]
    # out of time before the first training stage: the report says so and nothing else ran
    text = pipeline.main([*argv, "--max-wall-s", "0.001"]).read_text()
    assert "**Partial**" in text and "`meta`" in text and not (out / "meta").exists()
    # a meta stage stopped after 1 of its 2 epochs (as a kill or --max-wall-s leaves it) ...
    from remap_jax.config import get_preset
    from remap_jax.runs import meta_train as meta_run

    assert not meta_run.train(get_preset("smoke", ("halfcheetah",)).meta, out / "meta" / "run", 0, max_wall_s=0.001)["finished"]
    # ... is continued from its checkpoint by the same command without the limit, then the rest runs
    report = pipeline.main(argv)
    assert [json.loads(line)["epoch"] for line in (out / "meta" / "run" / "metrics.jsonl").read_text().splitlines()] == [1, 2]
    text = report.read_text()
    assert "**Partial**" not in text
    assert "halfcheetah" in text and "paper (HalfCheetah)" in text and "target_source=inferred" in text
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["config"]["preset"] == "smoke" and cfg["packages"]["mujoco-mjx"] == "3.17.0"
    done = json.loads((out / "envs" / "halfcheetah" / "DONE.json").read_text())
    assert done["finite"] and done["env_steps"] == done["num_envs"] * done["steps"] and done["mean_reward"] < 0
    keys = {
        "agent",
        "target_source",
        "seeds",
        "episodes_per_task",
        "horizon",
        "goal_mse_mean",
        "goal_mse_final",
        "vel_mse_mean",
        "vel_mse_first10",
        "vel_mse_final",
        "task_accuracy",
        "fall_rate",
        "per_task",
        "env_steps",
    }
    for mode in ("task", "inferred"):
        ev = json.loads((out / "deploy" / "halfcheetah" / mode / "eval.json").read_text())
        assert keys <= set(ev) and ev["target_source"] == mode and ev["horizon"] == 8 and ev["seeds"] == 2
        assert ev["controller_x"] == PRESET_X_OBSERVATION  # the smoke controller's own, no --controller-x given
        assert set(ev["env_steps"]) == {"meta", "low_level", "deploy_adaptation"} and ev["env_steps"]["deploy_adaptation"] > 0
        assert len(ev["per_task"]["goal_forward"]["mse_per_step"]) == 8 and len(ev["per_task"]["velocity_backward"]["targets"]) == 2
        for f in ("mse_per_step.png", "tracking.png", "latent_tsne.png", "confusion.png", "encoding_regression.png"):
            assert (out / "deploy" / "halfcheetah" / mode / f).exists(), f
    stamps = {p: p.stat().st_mtime_ns for p in out.rglob("DONE.json")}
    assert len(stamps) == 5  # envs (simplified, halfcheetah), meta, low_level, deploy
    capsys.readouterr()
    pipeline.main(argv)
    assert capsys.readouterr().out.count("done already, skipped") >= 4
    assert {p: p.stat().st_mtime_ns for p in out.rglob("DONE.json")} == stamps

    # the pipeline's modules deployed with the authors' protocol on the paper's 12 targets, as a
    # row of deploy_protocols.py; its eval.json names the protocol and every switch
    import deploy_eval
    import deploy_protocols

    from remap_jax.config import LEAKS, TASK_NAMES, ConfigError
    from remap_jax.paper import PAPER_TARGETS
    from remap_jax.runs import deploy_eval as deploy_run

    mods = ["--agent", "halfcheetah", "--meta", str(out / "meta" / "run"), "--low", str(out / "low_level" / "halfcheetah" / "run")]
    argv = ["--preset", "smoke", *mods, "--out", str(tmp_path / "prot"), "--rows", "authors, paper's targets", "--no-docs"]
    res = deploy_protocols.main(argv)
    ev = json.loads((tmp_path / "prot" / "authors_paper_s_targets" / "halfcheetah" / "task" / "eval.json").read_text())
    assert ev == json.loads(json.dumps(res["authors, paper's targets"]))
    assert ev["protocol"] == "authors" and ev["leaks"] == list(LEAKS) and ev["decoder_finetuned"] and ev["lock_start_step"] == 55
    # 2 episodes per task at the smoke preset: each task's first two of the paper's targets
    assert [ev["per_task"][n]["targets"] for n in TASK_NAMES] == [[pytest.approx(v) for v in t[:2]] for t in PAPER_TARGETS]
    md = (tmp_path / "prot" / "halfcheetah" / "protocols.md").read_text()
    assert "| paper (its figure) | 2.16 |" in md and "| authors, paper's targets |" in md
    # a second run reads the finished row instead of deploying again
    with monkeypatch.context() as m:
        m.setattr(deploy_run, "deploy", lambda *a, **k: pytest.fail("a finished row was deployed again"))
        assert deploy_protocols.main(argv)["authors, paper's targets"]["goal_mse_mean"] == ev["goal_mse_mean"]
        # ... but not one made with other modules saved since under a path: refused by the
        # fingerprints its config.json records, or, for a row from before they were recorded,
        # by the env steps of its eval.json
        other = tmp_path / "low_other"
        shutil.copytree(out / "low_level" / "halfcheetah" / "run" / "controller", other)
        (other / "note.txt").write_text("trained on since")
        with pytest.raises(ConfigError, match="fingerprint differs"):
            deploy_protocols.main([*argv[:6], "--low", str(other), *argv[8:]])
        cfg_file = tmp_path / "prot" / "authors_paper_s_targets" / "halfcheetah" / "config.json"
        saved = json.loads(cfg_file.read_text())
        assert saved["config"]["modules"]["low"]["env_steps"] == ev["env_steps"]["low_level"]
        cfg_file.write_text(json.dumps({**saved, "config": {k: v for k, v in saved["config"].items() if k != "modules"}}))
        assert deploy_protocols.main([*argv[:6], "--low", str(other), *argv[8:]])["authors, paper's targets"] == ev
        ev_file = tmp_path / "prot" / "authors_paper_s_targets" / "halfcheetah" / "task" / "eval.json"
        ev_file.write_text(json.dumps({**ev, "env_steps": {**ev["env_steps"], "low_level": ev["env_steps"]["low_level"] + 1}}))
        with pytest.raises(ConfigError, match="env steps"):
            deploy_protocols.main(argv)
        ev_file.write_text(json.dumps(ev))
        cfg_file.write_text(json.dumps(saved))
    # deploy_eval keeps a training run's folder rules: a deployment's config.json (commit,
    # packages, device), a second run into the folder refused, --resume reading the finished
    # modes without deploying again, another config refused by field; "strict" with the true
    # target refused; all before anything runs
    row = tmp_path / "prot" / "authors_paper_s_targets"
    record = json.loads((row / "halfcheetah" / "config.json").read_text())
    assert record["config"]["deploy"]["protocol"] == "authors" and record["git_commit"] is not None and "device" in record
    assert not (row / "halfcheetah" / "metrics.jsonl").exists()
    again = ["--preset", "smoke", *mods, "--out", str(row), "--protocol", "authors", "--targets", "paper", "--modes", "task"]
    stamp = (row / "halfcheetah" / "task" / "eval.json").stat().st_mtime_ns
    with pytest.raises(RunDirError, match="already holds a run"):
        deploy_eval.main(again)
    monkeypatch.setattr(deploy_run, "evaluator", lambda *a, **k: pytest.fail("a finished mode was deployed again"))
    assert deploy_eval.main([*again, "--resume"])["task"] == ev
    with pytest.raises(RunDirError, match=r"differs .*episodes_per_task"):
        deploy_eval.main([*again, "--resume", "--episodes-per-task", "3"])
    assert (row / "halfcheetah" / "task" / "eval.json").stat().st_mtime_ns == stamp
    with pytest.raises(ConfigError, match="strict"):
        deploy_eval.main(["--preset", "smoke", *mods, "--out", str(tmp_path / "strict"), "--protocol", "strict", "--modes", "task"])
    with pytest.raises(ConfigError, match="leaks"):
        deploy_eval.main(["--preset", "smoke", *mods, "--out", str(tmp_path / "leak"), "--leaks", "route_goal"])
    assert not (tmp_path / "strict").exists() and not (tmp_path / "leak").exists()


def test_pipeline_group_stage_wiring(tmp_path, monkeypatch):
    """``--low-level-group``: the bodies without a given controller are trained as one group
    (every body with the shared overrides and the budget), each body's stage records its
    controller from the group's folder, and the report counts each body's env steps once."""
    from rich.console import Console

    from remap_jax.cli import parse
    from remap_jax.config import get_preset
    from remap_jax.runs import deploy_eval as deploy_run

    calls = {}

    def group_train(group, out, seed, resume=False, max_wall_s=None):
        calls["group"] = (group, out, resume)
        return {"finished": True, "bodies": {c.env.name: {"agent": c.env.name, "finished": True, "env_steps": 100 * (i + 1)}
                                             for i, c in enumerate(group.bodies)}}  # fmt: skip

    def deploy(cfg, agent, meta, low, out, seed=0, resume=False):
        calls.setdefault("deploy", []).append((agent, low))
        return {m: {"env_steps": {"deploy_adaptation": 5}} for m in ("task", "inferred")}

    monkeypatch.setattr(group_run, "train", group_train)
    monkeypatch.setattr(deploy_run, "deploy", deploy)
    monkeypatch.setattr(pipe, "module_record", lambda d: (d, {"env_steps": 7}))
    monkeypatch.setattr(pipe, "controller_record", lambda d: (d, {"env_steps": 1000}))
    agents = ("hopper", "walker2d", "ant")
    argv = ["--preset", "smoke", "--out", str(tmp_path), "--low-level-group", "--low-level.sac.batch-size", "8",
            "--low-level.max-env-steps", "5000"]  # fmt: skip
    _, cfg, _ = parse(argv, "pipeline.py", lambda ns: get_preset(ns.preset, agents))
    stages = pipe.run_stages(cfg, tmp_path, 0, pipe.module_sources(cfg, "all", "given/meta", {"walker2d": "given/walker2d"}), Console())
    group, group_out, resume = calls["group"]
    assert [c.env.name for c in group.bodies] == ["hopper", "ant"] and not resume
    assert [(c.sac.batch_size, c.max_env_steps) for c in group.bodies] == [(8, 5000)] * 2
    assert group.bodies[1].epochs == get_preset("smoke", ("ant",)).low_level.epochs
    assert stages.stopped is None and group_out == tmp_path / "low_level" / "group" / "run"
    assert stages.records["low_level/ant"]["source"] == str(group_out / "ant") and stages.records["low_level/ant"]["env_steps"] == 200
    assert stages.records["low_level/walker2d"] == {**stages.records["low_level/walker2d"], "source": "given/walker2d", "trained": False}
    assert calls["deploy"] == [("hopper", str(group_out / "hopper")), ("walker2d", "given/walker2d"), ("ant", str(group_out / "ant"))]
    report = pipe.write_report(tmp_path, cfg, [], stages).read_text()
    total = next(line for line in report.splitlines() if line.startswith("| total"))
    assert total.split("|")[2].strip() in ("1322", "1,322")  # meta 7 + 100 + 1000 + 200 + 3 deploys x 5
    assert all((tmp_path / n / "DONE.json").exists() for n in ("meta", "low_level/group", "low_level/hopper", "deploy/ant"))


def test_pipeline_stops_after_an_unfinished_stage(tmp_path, monkeypatch):
    """A training stage that returns ``finished: false`` (its --max-wall-s share spent) gets no
    DONE.json and no later stage runs; the stage is told the time left."""
    from rich.console import Console

    from remap_jax.config import get_preset
    from remap_jax.runs import deploy_eval as deploy_run
    from remap_jax.runs import meta_train as meta_run

    seen = []
    monkeypatch.setattr(
        meta_run, "train", lambda cfg, out, seed, resume=False, max_wall_s=None: seen.append(max_wall_s) or {"finished": False}
    )
    monkeypatch.setattr(deploy_run, "deploy", lambda *a, **k: pytest.fail("deploy ran after an unfinished stage"))
    cfg = get_preset("smoke", ("hopper",))
    stages = pipe.run_stages(cfg, tmp_path, 0, pipe.module_sources(cfg, "all", None, {}), Console(), pipe.Clock(100.0))
    assert stages.stopped == "meta" and list(stages.records) == ["meta"] and not (tmp_path / "meta" / "DONE.json").exists()
    assert 99.0 < seen[0] <= 100.0


def test_pipeline_refuses_other_config_in_same_dir(tmp_path):
    out = tmp_path / "pipe"
    out.mkdir()
    (out / "config.json").write_text(json.dumps({"config": {"preset": "paper"}}))
    with pytest.raises(RunDirError, match=r"differs .*preset: saved 'paper', now 'smoke'"):
        pipeline.main(["--preset", "smoke", "--out", str(out), "--agents", "halfcheetah"])
    # the old record is untouched
    assert json.loads((out / "config.json").read_text()) == {"config": {"preset": "paper"}}


def test_cli_override_and_validation(tmp_path):
    from remap_jax.cli import parse
    from remap_jax.config import get_preset

    _, cfg, _ = parse(["--preset", "smoke", "--out", str(tmp_path), "--meta.context-len", "4"], "t", lambda ns: get_preset(ns.preset))
    assert cfg.meta.context_len == 4
    with pytest.raises(ConfigError, match=r"meta\.context_len"):
        parse(["--preset", "smoke", "--out", str(tmp_path), "--meta.context-len", "400"], "t", lambda ns: get_preset(ns.preset))


def test_markdown_table_formats_counts_floats_and_missing_values():
    text = markdown_table([{"a": 2149154, "b": 0.12345, "c": None}, {"a": True, "b": 38.1e6}], ["a", "b", "c"])
    assert text.splitlines() == ["| a | b | c |", "|---|---|---|", "| 2,149,154 | 0.123 |  |", "| True | 38,100,000 |  |"]


def test_bench_sac_scaling_table_from_saved_rows(tmp_path, monkeypatch):
    """``--scaling --docs-from``: the weak-scaling table from a saved bench_sac_scaling.json
    (rows as :func:`remap_jax.runs.bench_sac.scaling` writes them, one of them not run)."""
    import bench_sac

    from remap_jax.runs import bench_sac as bench_sac_run

    monkeypatch.setattr(bench_sac_run, "DOCS", tmp_path / "benchmarks.md")
    row = {"env": "halfcheetah", "updates": 8, "placement": "vmap", "device": "GPU X", "preset": "paper", "unroll": 1}
    rows = [{**row, "devices": 1, "ours": {"env_steps_per_s": 12000.0, "grad_updates_per_s": 750.0}},
            {**row, "devices": 2, "ours": {"env_steps_per_s": 20000.0, "grad_updates_per_s": 625.0}},
            {**row, "devices": 8, "placement": "devices", "ours": None, "note": "not run: 1 device(s) visible"}]  # fmt: skip
    (tmp_path / "s.json").write_text(json.dumps(rows))
    argv = ["--preset", "paper", "--out", str(tmp_path / "o"), "--scaling", "1", "--docs-from", str(tmp_path / "s.json")]
    assert bench_sac.main(argv) == rows
    lines = (tmp_path / "benchmarks.md").read_text().splitlines()
    body = [ln for ln in lines if ln.startswith("| halfcheetah")]
    assert body == ["| halfcheetah | 8 | 1 | vmap | GPU X | 128 | 512 | 12,000 | 750 |",
                    "| halfcheetah | 8 | 2 | vmap | GPU X | 256 | 1,024 | 20,000 | 625 |",
                    "| halfcheetah | 8 | 8 | devices | GPU X | 1,024 | 4,096 | not run: 1 device(s) visible | - |"]  # fmt: skip
    assert any("128 envs and batch 512 per shard" in ln for ln in lines)
    (tmp_path / "b.json").write_text(json.dumps([{"env": "halfcheetah", "ours": {}, "brax": {}}]))  # a bench_sac.json
    with pytest.raises(ValueError, match=r"b\.json: no rows with all of \['devices', 'ours'\]"):
        bench_sac.main([*argv[:-1], str(tmp_path / "b.json")])


def test_bench_sac_seconds_to_a_return_and_the_fast_recipe(tmp_path, monkeypatch):
    """``--target-return``: the wall seconds at the first evaluation reaching it (hand-made
    evaluations), in the docs table beside brax's; ``--ours-recipe fast`` runs ours with the
    fast preset's SAC sizes, and every evaluation carries its wall seconds."""
    import bench_sac

    from remap_jax.runs import bench_sac as bench_sac_run

    evals = [(0, -50.0, 10.0), (1000, 2500.0, 40.0), (2000, 3100.0, 70.0), (3000, 2900.0, 100.0), (4000, 3500.0, 130.0)]
    assert bench_sac_run.seconds_to(evals, 3000.0) == 70.0 and bench_sac_run.seconds_to(evals, 4000.0) is None
    monkeypatch.setattr(bench_sac_run, "DOCS", tmp_path / "benchmarks.md")
    trainer = {"env_steps_per_s": 1e4, "grad_updates_per_s": 1e3, "first_epoch_s": 5.0}
    row = {"env": "halfcheetah", "updates": 8, "device": "GPU X", "target_return": 3000.0, "ours_recipe": "fast",
           "ours": {**trainer, "evals": evals, "seconds_to_target": 70.0}, "brax": {**trainer, "evals": evals[:2], "seconds_to_target": None}}  # fmt: skip
    (tmp_path / "r.json").write_text(json.dumps([row]))
    bench_sac.main(["--preset", "paper", "--out", str(tmp_path / "o"), "--docs-from", str(tmp_path / "r.json")])
    table = [ln for ln in (tmp_path / "benchmarks.md").read_text().splitlines() if ln.startswith("|")]
    header, body = [c.strip() for c in table[0].split("|")], [c.strip() for c in table[2].split("|")]
    assert body[header.index("ours s to 3000")] == "70" and body[header.index("brax s to 3000")] == "not reached"
    assert "ours: the fast recipe's SAC" in body[header.index("options")]

    fast = bench_sac_run.recipe_sac("fast", "halfcheetah")
    assert (fast.num_envs, fast.batch_size, fast.critic_layer_norm) == (1024, 4096, True) and bench_sac_run.recipe_sac(
        "bench", "ant"
    ) is None
    # the recipe's own sizes, scaled down to the CPU (its other settings kept: LayerNorm critics, policy delay, ...)
    small = dataclasses.replace(
        fast, num_envs=4, batch_size=32, prefill_steps=3, grad_updates_per_step=2, hidden=(16,), critic_hidden=(16,)
    )
    monkeypatch.setattr(bench_sac_run, "recipe_sac", lambda recipe, name: small if recipe == "fast" else None)
    out = bench_sac.main(
        ["--preset", "smoke", "--out", str(tmp_path / "run"), "--no-brax", "--ours-recipe", "fast", "--target-return=-1e9"]
    )
    ours = out[0]["ours"]
    assert ours["sac"] == {"num_envs": 4, "batch_size": 32, "grad_updates_per_step": 2} and ours["evals"][0][0] == 4 * 3
    times = [e[2] for e in ours["evals"]]
    assert len(times) == 2 and 0 < times[0] < times[1] and ours["seconds_to_target"] == times[0]


def test_markdown_section_update(tmp_path):
    p = tmp_path / "b.md"
    update_markdown_section(p, "a", "one", title="T")
    update_markdown_section(p, "b", "two")
    update_markdown_section(p, "a", "three")
    text = p.read_text()
    assert text.startswith("# T") and "three" in text and "two" in text and "one" not in text
    assert text.index("three") < text.index("two")


def test_sac_train_smoke_checkpoints_and_resumes(tmp_path):
    import sac_train

    out = tmp_path / "sac"
    argv = ["--preset", "smoke", "--out", str(out), "--env", "simplified"]
    # stopped by the wall-clock limit after the first chunk: it checkpoints step 10 of 20
    first = sac_train.main([*argv, "--max-wall-s", "1e-6"])
    assert first["steps"] == 10
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert rows[-1]["step"] == 10 and {"critic_loss", "actor_loss", "alpha", "eval_return", "env_steps"} <= set(rows[-1])
    with pytest.raises(RunDirError, match="already holds a run"):
        sac_train.main(argv)
    resumed = sac_train.main([*argv, "--resume"])
    assert resumed["steps"] == 20 and resumed["env_steps"] == 4 * (8 + 20)
    assert [json.loads(line)["step"] for line in (out / "metrics.jsonl").read_text().splitlines()] == [10, 20]
    with pytest.raises(RunDirError, match="differs"):
        sac_train.main([*argv, "--resume", "--total-steps", "40"])


def test_sweep_isolates_a_nan_member(tmp_path, monkeypatch):
    """A member whose learning rate is NaN is reported diverged; the finite member's numbers are
    exactly those of a sweep without the NaN member (lanes of a vmap do not interact).  The
    command line refuses a NaN (HP_RANGES); the range check is let through here, since what is
    tested is a member that diverges."""
    import sweep

    from remap_jax import cli

    monkeypatch.setattr(cli, "check_hparam", lambda name, value, source="hp": value)
    base = ["--preset", "smoke", "--env", "simplified", "--seeds", "1"]
    mixed = sweep.main([*base, "--out", str(tmp_path / "a"), "--grid", "lr_critic=nan,1e-3"])
    clean = sweep.main([*base, "--out", str(tmp_path / "b"), "--grid", "lr_critic=1e-3"])
    assert [r["status"] for r in mixed] == ["diverged (NaN)", "ok"] and mixed[0]["eval_return"] is None
    assert clean[0]["status"] == "ok"
    np.testing.assert_allclose(mixed[1]["eval_return"], clean[0]["eval_return"], rtol=1e-5)
    saved = json.loads((tmp_path / "a" / "sweep.json").read_text())
    assert saved["members"] == json.loads(json.dumps(mixed))
    assert "diverged (NaN)" in (tmp_path / "a" / "sweep.md").read_text()
    rows = [json.loads(line) for line in (tmp_path / "a" / "metrics.jsonl").read_text().splitlines()]
    assert [r["members_diverged"] for r in rows] == [1, 1]
    with pytest.raises(ConfigError, match="grid"):
        sweep.main([*base, "--out", str(tmp_path / "c"), "--grid", "learning_rate=1e-3"])


@pytest.mark.mjx
@pytest.mark.xdist_group("halfcheetah")
def test_low_level_train_smoke_writes_outputs_and_resumes(tmp_path):
    import low_level_train

    from remap_jax.low_level import load_controller

    out = tmp_path / "low"
    argv = ["--agent", "halfcheetah", "--preset", "smoke", "--out", str(out)]
    first = low_level_train.main([*argv, "--max-wall-s", "1e-6"])  # stopped after one chunk
    assert not first["finished"] and (out / "checkpoints").exists()
    assert json.loads((out / "eval_commands.json").read_text())["finished"] is False
    res = low_level_train.main([*argv, "--resume"])
    assert res["finished"] and res["epochs_done"] >= 2
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [10 * (i + 1) for i in range(len(rows))] and len(rows) >= 2
    assert {"reward", "tracking_error", "epoch", "horizon_mean", "critic_loss", "env_steps", "wall_s"} <= set(rows[-1])
    for f in ("reward_curve.png", "command_tracking.png", "eval_commands.json", "controller/controller.json", "config.json"):
        assert (out / f).exists(), f
    saved = json.loads((out / "eval_commands.json").read_text())
    assert set(saved["fixed_commands"]["abs_error_mean"]) == {"goal_forward", "goal_backward", "velocity_forward", "velocity_backward"}
    assert all(v is not None and v >= 0 for v in saved["switching_commands"]["abs_error_mean"].values())
    meta = json.loads((out / "controller" / "controller.json").read_text())
    ctl = load_controller(out / "controller", low_level_preset("smoke", "halfcheetah"), meta["obs_size"], meta["act_size"])
    assert ctl.actor_params["params"]["MLP_0"]["Dense_0"]["kernel"].shape[0] == meta["obs_size"] == 18 + 4
    # going on from the stopped run's controller in a fresh directory (no checkpoints, no replay)
    first_ctl = tmp_path / "first_controller"
    shutil.copytree(out / "controller", first_ctl)  # the finished run's; first's was overwritten
    nxt = low_level_train.main([*argv[:-1], str(tmp_path / "next"), "--continue-from", str(first_ctl)])
    origin = json.loads((tmp_path / "next" / "continued_from.json").read_text())
    assert origin["epochs"] == meta["epochs"] and nxt["continued_from"] == origin
    assert nxt["env_steps"] == meta["env_steps"] + 4 * 8  # its own prefill (4 envs x 8) and no chunk: the curriculum was done
    assert nxt["epochs_done"] == meta["epochs"] and nxt["finished"]
    again = load_controller(tmp_path / "next" / "controller", low_level_preset("smoke", "halfcheetah"), meta["obs_size"], meta["act_size"])
    np.testing.assert_array_equal(
        again.actor_params["params"]["MLP_0"]["Dense_0"]["kernel"], ctl.actor_params["params"]["MLP_0"]["Dense_0"]["kernel"]
    )
    # ... with more epochs than one chunk can run and an env-step budget of its prefill and one
    # chunk: training-schedule fields may change (and are recorded), the body may not; the
    # budget ends the run (between chunks) before the epochs do; the reward's term weights may
    # change too (a reshaped reward), its form may not
    budget = nxt["env_steps"] + 4 * 10
    schedule = ["--epochs", "1000", "--max-env-steps", str(budget), "--healthy-bonus", "2"]
    more = low_level_train.main(
        [*argv[:-1], str(tmp_path / "more"), "--continue-from", str(out), *schedule]
    )  # a run dir holds its controller/
    assert more["continued_from"]["changed"] == {"epochs": [2, 1000], "max_env_steps": [0, budget], "healthy_bonus": [10.0, 2.0]}
    assert more["continued_from"]["from"] == str(out / "controller")
    assert more["finished"] and more["budget_reached"] and more["env_steps"] == budget and meta["epochs"] <= more["epochs_done"] < 1000
    assert len((tmp_path / "more" / "metrics.jsonl").read_text().splitlines()) == 1
    assert not res["budget_reached"]
    with pytest.raises(ConfigMismatchError, match=r"sac\.hidden"):
        low_level_train.main([*argv[:-1], str(tmp_path / "wider"), "--continue-from", str(first_ctl), "--sac.hidden", "64", "64"])
    assert not (tmp_path / "wider").exists()  # refused before the run dir is made
    with pytest.raises(ConfigMismatchError, match=r"reward"):
        low_level_train.main([*argv[:-1], str(tmp_path / "reshaped"), "--continue-from", str(first_ctl), "--reward", "relative"])
    with pytest.raises(CheckpointNotFoundError, match=r"controller\.json"):
        low_level_train.main([*argv[:-1], str(tmp_path / "none"), "--continue-from", str(tmp_path / "missing")])


def test_max_chunks_counts_what_is_left_of_the_budget():
    """The chunk count of a low-level run (its loop bound and progress total) by hand: 4 envs x
    10 steps a chunk and a budget of 1,000 env steps give ceil(1000 / 40) + 1 = 26 chunks from
    scratch; a continued run whose saved controller brought 900 steps has ceil(100 / 40) + 1 =
    4 left, counted after the chunks already run when it resumes at chunk 5; a spent budget
    leaves the one spare chunk."""
    cfg = low_level_preset("smoke", "hopper")
    cfg = dataclasses.replace(cfg, epochs=10**6, max_env_steps=1000, chunk_steps=10, sac=dataclasses.replace(cfg.sac, num_envs=4))
    assert low_run.max_chunks(cfg) == 26
    assert low_run.max_chunks(cfg, env_steps=900) == 4
    assert low_run.max_chunks(cfg, env_steps=900, start=5) == 9
    assert low_run.max_chunks(cfg, env_steps=1200, start=3) == 4
    no_budget = dataclasses.replace(cfg, max_env_steps=0, epochs=2, rollouts_per_epoch=3)  # (2 * 3 + 4) episodes of the longest horizon
    assert low_run.max_chunks(no_budget, env_steps=10**6) == math.ceil(10 * max(cfg.curriculum.horizons) / 40) + 1


def test_paper_budget_flags_give_each_body_the_paper_env_steps(tmp_path, monkeypatch):
    import low_level_group
    import low_level_train

    seen = {}
    monkeypatch.setattr(group_run, "train", lambda group, *a: seen.setdefault("group", group))
    monkeypatch.setattr(low_run, "train", lambda cfg, *a: seen.setdefault("alone", cfg))
    low_level_group.main(["--agents", "hopper", "ant", "--preset", "smoke", "--out", str(tmp_path / "g"), "--paper-budget"])
    assert [c.max_env_steps for c in seen["group"].bodies] == [5_520_000, 3_300_000]
    low_level_train.main(["--agent", "walker2d", "--preset", "smoke", "--out", str(tmp_path / "a"), "--paper-budget"])
    assert seen["alone"].max_env_steps == 6_870_000
    with pytest.raises(ConfigError, match="max_env_steps"):  # one budget or the other
        low_level_train.main(
            ["--agent", "walker2d", "--preset", "smoke", "--out", str(tmp_path / "b"), "--paper-budget", "--max-env-steps", "900"]
        )


def test_meta_hparams_parse_with_clear_errors(tmp_path):
    import meta_train

    from remap_jax.cli import parse_hparams
    from remap_jax.config import meta_preset
    from remap_jax.hparams import MetaHParams, SACHParams

    assert parse_hparams(["beta_kl=1e-2", "lambda_y=0.5"], meta_train.HP_NAMES) == {"beta_kl": 0.01, "lambda_y": 0.5}
    # the high-level SAC's hyperparameters too (the authors' policy lr and temperature), each in its place
    from remap_jax.runs.meta_train import make_hparams

    hp = make_hparams({"lr_actor": 3e-5, "init_alpha": 0.2, "beta_kl": 0.01, "dpmm_alpha": 2.0}, meta_preset("smoke"))
    assert np.allclose([hp.sac.lr_actor, hp.sac.init_alpha, hp.meta.beta_kl, hp.dpmm.alpha], [3e-5, 0.2, 0.01, 2.0])
    assert float(hp.sac.lr_critic) == float(SACHParams.default().lr_critic) and float(hp.meta.lr_vae) == float(MetaHParams.default().lr_vae)
    with pytest.raises(ConfigError, match="lambda_y"):
        parse_hparams(["beta=1"], meta_train.HP_NAMES)
    with pytest.raises(ConfigError, match="a number"):
        parse_hparams(["beta_kl=big"], meta_train.HP_NAMES)
    with pytest.raises(ConfigError, match="target_head"):  # a weight without its term, refused before anything is written
        meta_train.main(["--preset", "smoke", "--out", str(tmp_path / "m"), "--hp", "lambda_m=2"])
    assert not (tmp_path / "m").exists()


def test_meta_sweep_member_equals_the_run_alone_and_a_nan_member_is_isolated(tmp_path, monkeypatch):
    """A vmapped meta sweep: the finite member's metrics and evaluation are those of
    ``meta_train.py`` with its hyperparameters and seed; the member with ``beta_kl = nan`` is
    reported as diverged and writes no module (the command line's range check, which refuses a
    NaN, let through: a member that diverges is what is tested)."""
    import meta_sweep
    import meta_train

    from remap_jax import cli

    monkeypatch.setattr(cli, "check_hparam", lambda name, value, source="hp": value)

    with pytest.raises(ConfigError, match="grid"):  # names are those of meta_train.py --hp
        meta_sweep.main(["--preset", "smoke", "--out", str(tmp_path / "bad"), "--grid", "lr_body=1e-3"])
    # with the decoder's target head (MetaConfig.target_head), so that its path is run end to end too
    table = meta_sweep.main(
        ["--preset", "smoke", "--out", str(tmp_path / "s"), "--grid", "beta_kl=nan,1e-3", "--seeds", "1", "--meta.target-head"]
    )
    alone = meta_train.main(["--preset", "smoke", "--out", str(tmp_path / "a"), "--hp", "beta_kl=1e-3", "--target-head"])
    assert [r["status"] for r in table] == ["diverged (non-finite loss)", "ok"]
    assert not (tmp_path / "s" / "members" / "00").exists() and (tmp_path / "s" / "members" / "01" / "meta_module").is_dir()
    member = json.loads((tmp_path / "s" / "members" / "01" / "eval.json").read_text())
    for k in ("task_accuracy", "episode_return", "dpmm_components", "dpmm_ari"):
        np.testing.assert_allclose(member[k], alone[k], rtol=1e-5, atol=1e-6, err_msg=k)
    for key in ("tracking_error_final_per_task", "target_head_error_per_task"):
        for task, err in alone[key].items():
            assert (err is None) == (member[key][task] is None)
            if err is not None:
                np.testing.assert_allclose(member[key][task], err, rtol=1e-4, err_msg=f"{key} {task}")
    assert any(alone["target_head_error_per_task"].values())
    logged = [json.loads(x) for x in (tmp_path / "s" / "metrics.jsonl").read_text().splitlines()]
    alone_log = [json.loads(x) for x in (tmp_path / "a" / "metrics.jsonl").read_text().splitlines()]
    assert [r["members_diverged"] for r in logged] == [1, 1]  # the means below are over the finite member alone
    for k in ("critic_loss", "inference_loss", "mse_target", "episode_return"):
        np.testing.assert_allclose(logged[-1][k], alone_log[-1][k], rtol=1e-4, err_msg=k)
    assert "diverged" in (tmp_path / "s" / "sweep.md").read_text()


def test_meta_train_smoke_writes_outputs_and_resumes(tmp_path):
    import meta_train

    from remap_jax.config import meta_preset
    from remap_jax.meta import load_module

    out = tmp_path / "meta"
    argv = ["--preset", "smoke", "--out", str(out), "--hp", "beta_kl=0.002", "dpmm_alpha=3"]
    first = meta_train.main([*argv, "--max-wall-s", "1e-6"])
    assert first["epochs_done"] == 1 and not first["finished"] and json.loads((out / "eval.json").read_text())["finished"] is False
    shutil.copytree(out / "meta_module", tmp_path / "first_module")  # the resume below overwrites it
    assert json.loads((out / "hparams.json").read_text()) == {"beta_kl": 0.002, "dpmm_alpha": 3.0}
    with pytest.raises(ConfigMismatchError, match="hparams"):  # a resume keeps the hyperparameters; the record stays
        meta_train.main([*argv[:-3], "--resume"])
    assert json.loads((out / "hparams.json").read_text()) == {"beta_kl": 0.002, "dpmm_alpha": 3.0}
    res = meta_train.main([*argv, "--resume"])
    assert res["finished"] and res["epochs_done"] == 2
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [1, 2]
    keys = {
        "episode_return",
        "reward",
        "rec_loss",
        "mse_state",
        "mse_reward",
        "ce_task",
        "kl",
        "critic_loss",
        "components",
        "elbo",
        "env_steps",
        "wall_s",
    }
    assert keys <= set(rows[-1])
    assert rows[-1]["env_steps"] == res["env_steps"] == 4 * 32 * (1 + 2)  # prefill episode + 2 epochs of 4 envs x 32 steps
    for f in ("eval.json", "reward_curve.png", "latent_tsne.png", "confusion.png", "tracking.png", "meta_module/meta_module.json"):
        assert (out / f).exists(), f
    saved = json.loads((out / "eval.json").read_text())
    assert 0 <= saved["task_accuracy"] <= 1 and -1 <= saved["dpmm_ari"] <= 1 and saved["dpmm_components"] >= 1
    counts = np.array(list(saved["dpmm_task_counts"].values()))  # components x tasks
    np.testing.assert_allclose(saved["dpmm_purity"], counts.max(1).sum() / counts.sum(), rtol=1e-6)
    for name in ("latent_mean_target_r2_per_task", "latent_sample_target_r2_per_task"):  # in-sample R^2 of a fit with intercept
        r2 = [v for v in saved[name].values() if v is not None]
        assert r2 and all(-1e-4 <= v <= 1 + 1e-4 for v in r2), saved[name]
    module = load_module(out / "meta_module", meta_preset("smoke"))
    assert module.prior.active.shape == (8,)

    # the module's held-out latents refitted under two priors (experiments/dpmm_refit.py)
    import dpmm_refit

    refit = dpmm_refit.main(["--meta", str(out), "--out", str(tmp_path / "refit"), "--points", "64", "--subsamples", "2", "--priors", "10:4", "1:1"])  # fmt: skip
    assert [(r["a0"], r["sF"], r["b0"]) for r in refit] == [(10.0, 4.0, 40.0), (1.0, 1.0, 1.0)]
    assert all(len(r["ari"]) == 2 and -1 <= r["ari_mean"] <= 1 and np.isfinite(r["fit_elbo"] + r["task_split_elbo"]).all() for r in refit)
    saved_refit = (tmp_path / "refit" / "dpmm_refit.json").read_text()
    assert json.loads(saved_refit)["rows"] == refit
    with pytest.raises(RunDirError, match="already holds a refit"):  # a rerun into the same folder keeps what is there
        dpmm_refit.main(["--meta", str(out), "--out", str(tmp_path / "refit")])
    assert (tmp_path / "refit" / "dpmm_refit.json").read_text() == saved_refit
    with pytest.raises(ConfigError, match="a0:sF"):
        dpmm_refit.main(["--meta", str(out), "--out", str(tmp_path / "bad"), "--priors", "10"])
    with pytest.raises(CheckpointNotFoundError):
        dpmm_refit.main(["--meta", str(tmp_path / "missing"), "--out", str(tmp_path / "bad")])

    # going on from the stopped run's module in a fresh directory (no checkpoints, no replay)
    first_module = tmp_path / "first_module"
    nxt = meta_train.main([*argv[:2], "--out", str(tmp_path / "next"), *argv[4:], "--continue-from", str(first_module)])
    origin = json.loads((tmp_path / "next" / "continued_from.json").read_text())
    assert origin == {"from": str(first_module), "epochs": 1, "env_steps": 4 * 32 * 2, "changed": {}} and nxt["continued_from"] == origin
    assert nxt["finished"] and nxt["epochs_done"] == 2
    assert nxt["env_steps"] == 4 * 32 * 2 + 4 * 32 * 2  # the module's, then a fresh prefill episode and epoch 2
    rows = [json.loads(line) for line in (tmp_path / "next" / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [2]
    before, after = load_module(first_module, meta_preset("smoke")), load_module(tmp_path / "next" / "meta_module", meta_preset("smoke"))
    assert int(after.policy.grad_steps) == int(before.policy.grad_steps) + 32  # the agent went on: one update per vectorized step
    with pytest.raises(ConfigMismatchError, match="hparams"):
        meta_train.main([*argv[:2], "--out", str(tmp_path / "other"), "--continue-from", str(first_module)])
    assert not (tmp_path / "other").exists()  # refused before the run dir is made
    with pytest.raises(CheckpointNotFoundError, match=r"meta_module\.json"):
        meta_train.main([*argv[:2], "--out", str(tmp_path / "none"), "--continue-from", str(tmp_path / "missing")])


def test_utd_study_reads_finished_runs_and_averages_windows(tmp_path, monkeypatch):
    """A finished run is read, not trained again; the windows and the mean over seeds are the
    hand-computed ones; a malformed setting is a clear error."""
    import utd_study

    errors = {"goal_forward": 1.0, "goal_backward": 2.0, "velocity_forward": 3.0, "velocity_backward": 4.0}
    for seed, scale in ((0, 1.0), (1, 3.0)):
        d = tmp_path / f"u2_b32_s{seed}"
        d.mkdir()
        (d / "config.json").write_text(json.dumps({"device": {"device_kind": "cpu", "platform": "cpu"}, "config": {}}))
        rows = [{"env_steps": 10 * i, "grad_steps": 5 * i, "wall_s": float(i), "tracking_error": scale * i, "reward": -float(i)}
                for i in range(1, 7)]  # fmt: skip
        (d / "metrics.jsonl").write_text("\n".join(json.dumps(r) for r in rows) + "\n")
        (d / "eval_commands.json").write_text(json.dumps({"finished": True, "fixed_commands": {"abs_error_mean": errors}}))
    argv = ["--agent", "halfcheetah", "--preset", "smoke", "--out", str(tmp_path), "--settings", "2:32", "--seeds", "0", "1", "--no-docs"]
    got = utd_study.main(argv)
    # env steps 10..60 in windows (0, 20], (20, 40], (40, 60]: rows {1, 2}, {3, 4}, {5, 6}
    assert [r["tracking_error"] for r in got] == [[1.5, 3.5, 5.5], [4.5, 10.5, 16.5]]
    assert got[0]["reward"] == [-1.5, -3.5, -5.5] and got[0]["grad_steps"] == 30 and got[0]["env_steps"] == 60
    assert got[0]["utd"] == 2 / 4 and got[0]["samples_per_env_step"] == 2 * 32 / 4  # the smoke preset's 4 envs
    assert json.loads((tmp_path / "utd_study.json").read_text()) == got
    from remap_jax.runs.utd_study import write_docs

    table = write_docs(got, low_level_preset("smoke", "halfcheetah"), "smoke")
    mean = next(line for line in table.splitlines() if "mean of 2" in line).split(" | ")
    assert mean[1:4] == ["1/2", "32", "16"] and mean[6:10] == ["3", "7", "11", "-5.5"] and mean[-1].rstrip(" |") == "4"
    with pytest.raises(ConfigError, match="UPDATES:BATCH"):
        utd_study.main([*argv[:6], "--settings", "4x1024"])
    with pytest.raises(ConfigError, match="batch_size"):  # checked before any run
        utd_study.main([*argv[:6], "--settings", "2:32", "1:100000", "--no-docs"])

    # a run that diverges is listed as such; the finished ones are still read
    from remap_jax.errors import DivergedError

    def diverge(cfg, out, *a, **kw):
        raise DivergedError("low-level halfcheetah: critic_loss is nan at step 10")

    monkeypatch.setattr(low_run, "train", diverge)
    got = utd_study.main([*argv[:6], "--settings", "2:32", "3:32", "--seeds", "0", "--no-docs"])
    assert got[0]["tracking_error"] == [1.5, 3.5, 5.5] and got[1] == {
        "updates": 3,
        "batch": 32,
        "seed": 0,
        "diverged": "low-level halfcheetah: critic_loss is nan at step 10",
    }
    assert "| 3:32 seed 0: diverged |" in write_docs(got, low_level_preset("smoke", "halfcheetah"), "smoke")


def test_every_sweepable_hyperparameter_has_a_range_checked_before_anything_is_written(tmp_path):
    """HP_RANGES covers SAC's, the meta stage's and the DPMM's hyperparameters (their defaults
    inside); --hp and --grid values outside, or not finite, are refused with the item and the
    range, rc 2, before a run directory exists (found: ``sweep.py --grid gamma=1.5 tau=0``
    trained, ``meta_train.py --hp lr_vae=-1`` diverged after 52 s)."""
    import dataclasses
    import subprocess
    import sys

    import meta_train

    from remap_jax.cli import parse_grid, parse_hparams
    from remap_jax.config import HP_RANGES, SAC_HP_NAMES, check_hparam
    from remap_jax.hparams import MetaHParams, SACHParams

    names = [f.name for f in dataclasses.fields(SACHParams)] + [f.name for f in dataclasses.fields(MetaHParams)] + ["dpmm_alpha"]
    assert sorted(HP_RANGES) == sorted(names)
    defaults = {**{k: float(v) for k, v in dataclasses.asdict(SACHParams.default()).items()},
                **{k: float(v) for k, v in dataclasses.asdict(MetaHParams.default()).items()}, "dpmm_alpha": 5.0}  # fmt: skip
    assert all(HP_RANGES[k].contains(v) for k, v in defaults.items())
    assert str(HP_RANGES["gamma"]) == "[0, 1)" and str(HP_RANGES["tau"]) == "(0, 1]" and str(HP_RANGES["beta_kl"]) == "[0, inf)"
    assert check_hparam("gamma", 0.0) == 0.0 and check_hparam("tau", 1.0) == 1.0
    for bad in ("gamma=1", "gamma=1.5", "tau=0", "lr_actor=-1e-4", "init_alpha=0", "target_entropy_scale=nan"):
        with pytest.raises(ConfigError, match=re.escape(bad.split("=")[0]) + r" a finite number in [\[(]"):
            parse_hparams([bad], SAC_HP_NAMES)
    with pytest.raises(ConfigError, match="repeats"):
        parse_hparams(["tau=0.01", "tau=0.02"], SAC_HP_NAMES)
    for bad in ("lr_vae=-1", "beta_kl=-5", "dpmm_alpha=-2", "lambda_s=inf"):
        with pytest.raises(ConfigError, match=re.escape(bad.split("=")[0]) + " a finite number in"):
            parse_hparams([bad], meta_train.HP_NAMES)
    with pytest.raises(ConfigError, match=r"gamma=1.5.*gamma a finite number in \[0, 1\)"):
        parse_grid(["gamma=0.99,1.5"], SAC_HP_NAMES)
    # the command lines: one line, rc 2, no run directory
    cases = {"sweep.py": ["--grid", "gamma=1.5", "tau=0"], "meta_train.py": ["--hp", "lr_vae=-1"], "sac_train.py": ["--hp", "tau=0"]}
    for script, args in cases.items():
        out = tmp_path / script
        done = subprocess.run([sys.executable, str(Path(__file__).resolve().parent.parent / "experiments" / script), "--preset", "smoke", "--out", str(out), *args],
                              capture_output=True, text=True, timeout=300)  # fmt: skip
        assert done.returncode == 2, (script, done.stderr[-2000:])
        assert "a finite number in" in done.stderr and "Traceback" not in done.stderr, script
        assert not out.exists(), script


def test_machine_and_int32_checks_come_before_the_run_directory(tmp_path):
    """Found: ``--sac.data-shards 2`` (now ``--parallel.data-shards``) on one device and
    ``--env.horizon 3000000000`` (an int32 overflow) both failed after the run directory existed,
    and the half-made folder then blocked the same ``--out``.  Both are now refused with the
    field and its range before."""
    import jax
    import sac_train

    out = tmp_path / "sac"
    base = ["--preset", "smoke", "--out", str(out), "--env", "simplified"]
    with pytest.raises(ConfigError, match=rf"parallel\.data_shards.*at most the {jax.device_count()} cpu device"):
        sac_train.main([*base, "--parallel.data-shards", str(jax.device_count() + 1), "--sac.num-envs", "4", "--sac.batch-size", "32"])
    with pytest.raises(ConfigError, match=r"env\.horizon.*below 2\*\*31"):
        sac_train.main([*base, "--env.horizon", "3000000000"])
    assert not out.exists()
    first = sac_train.main([*base, "--max-wall-s", "1e-6"])  # the same --out then takes a run
    assert first["steps"] == 10 and (out / "config.json").exists()


def test_training_programs_end_with_a_summary(tmp_path, capsys):
    """``print_summary``: a line of the result's scalars, one per member where an entry holds a
    result per member; ``sac_train.py`` ends with it."""
    from remap_jax.cli import print_summary

    result = {"finished": False, "env_steps": 1200, "curve": [1, 2], "bodies": {"hopper_s0": {"env_steps": 600, "test": {"a": 1}},
                                                                                 "hopper_s1": {"env_steps": 600}}}  # fmt: skip
    lines = print_summary("low_level_group.py", result, "runs/g")
    assert lines == ['low_level_group.py done -> runs/g: {"finished": false, "env_steps": 1200}',
                     '  bodies hopper_s0: {"env_steps": 600}', '  bodies hopper_s1: {"env_steps": 600}']  # fmt: skip
    assert capsys.readouterr().out.splitlines() == lines
    import sac_train

    res = sac_train.main(["--preset", "smoke", "--out", str(tmp_path / "s"), "--env", "simplified", "--hp", "gamma=0.97"])
    last = capsys.readouterr().out.splitlines()[-1]
    assert (
        last.startswith(f"sac_train.py done -> {tmp_path / 's'}: ") and json.loads(last.split(": ", 1)[1])["env_steps"] == res["env_steps"]
    )
    assert json.loads((tmp_path / "s" / "hparams.json").read_text()) == {"gamma": 0.97}
    assert json.loads((tmp_path / "s" / "config.json").read_text())["config"]["hparams"] == {"gamma": 0.97}


def test_pipeline_cpu_deploys_at_the_quick_size_and_says_what_it_will_run(tmp_path):
    """The README's main command (``--preset cpu``) deploys at :data:`QUICK_DEPLOY`'s size, the
    whole study (``--study``) at the `cpu` deployment preset's; it starts with the plan: each
    stage with the module it uses or trains, stages already done skipped, and the estimate from
    the measured seconds per stage (all four committed modules: 3 + 4 x 25 + 4 x 185 s)."""
    import jax

    from remap_jax.config import BODIES, QUICK_DEPLOY, deploy_preset, get_preset

    cfg, study = get_preset("cpu"), get_preset("cpu", study=True)
    assert {k: getattr(cfg.deploy, k) for k in QUICK_DEPLOY} == QUICK_DEPLOY and study.deploy == deploy_preset("cpu")
    assert cfg.meta == study.meta and cfg.low_level == study.low_level and get_preset("paper", study=True) == get_preset("paper")
    sources = pipe.Sources("checkpoints/meta", {a: f"checkpoints/{a}" for a in BODIES})
    lines = pipe.plan(cfg, sources, False, tmp_path)
    assert "  meta: use checkpoints/meta" in lines and "  low_level/ant: use checkpoints/ant" in lines
    assert "  deploy/hopper: 2 seeds x 4 episodes per task, after 4 adaptation episodes per task" in lines
    if jax.default_backend() == "cpu":
        assert lines[-1] == f"about {(3 + 4 * 25 + 4 * 185) / 60:.0f} minutes on a 2-core CPU"
    # a stage done already is skipped and not counted; a module to train is
    (tmp_path / "deploy" / "ant").mkdir(parents=True)
    (tmp_path / "deploy" / "ant" / "DONE.json").write_text("{}")
    lines = pipe.plan(cfg, sources._replace(low={**sources.low, "walker2d": None}), False, tmp_path)
    assert "  deploy/ant: done already, skipped" in lines and "  low_level/walker2d: train" in lines
    if jax.default_backend() == "cpu":
        assert lines[-1] == f"about {(3 + 4 * 25 + 250 + 3 * 185) / 60:.0f} minutes on a 2-core CPU"
    # the committed modules are what --train auto finds; --train all trains every stage
    assert pipe.module_sources(cfg, "auto", None, {}) == pipe.Sources(
        str(pipe.CHECKPOINTS / "meta"), {a: str(pipe.CHECKPOINTS / a) for a in BODIES}
    )
    assert pipe.module_sources(cfg, "all", None, {"ant": "x"}) == pipe.Sources(None, {a: "x" if a == "ant" else None for a in BODIES})
