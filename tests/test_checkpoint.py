from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from remap_jax.checkpoint import (
    CheckpointCorruptError,
    Checkpointer,
    CheckpointError,
    CheckpointNotFoundError,
    ConfigMismatchError,
    FrozenSpec,
    check_config,
    config_diff,
    find_record,
    restore_frozen,
    save_frozen,
)


class TrainState(NamedTuple):
    params: dict
    step: jax.Array
    key: jax.Array


def _state(seed: int = 0) -> TrainState:
    k = jax.random.PRNGKey(seed)
    return TrainState(
        params={"w": jax.random.normal(k, (3, 4)), "b": jnp.arange(4, dtype=jnp.float32) * 1e-7},
        step=jnp.int32(17 + seed),
        key=jax.random.split(k)[0],
    )


def _assert_equal(a, b):
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b), strict=True):
        assert np.asarray(x).dtype == np.asarray(y).dtype
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_round_trip_is_exact(tmp_path):
    ck = Checkpointer(tmp_path / "ck")
    st = _state()
    ck.save(5, st, config={"lr": 3e-4, "hidden": (32, 32)}, env_steps=1234)
    restored, meta = ck.restore(_state(1))
    _assert_equal(restored, st)
    assert isinstance(restored, TrainState)
    assert meta == {"step": 5, "config": {"lr": 3e-4, "hidden": [32, 32]}, "env_steps": 1234}
    ck.restore(_state(1), expect_config={"lr": 3e-4, "hidden": (32, 32)})  # same config: fine
    with pytest.raises(ConfigMismatchError, match="lr"):
        ck.restore(_state(1), expect_config={"lr": 1e-3, "hidden": (32, 32)})


def test_restored_state_keeps_weak_types_so_a_resumed_program_is_not_compiled_anew(tmp_path):
    # brax's running statistics hold std_eps as a Python float: a weakly typed leaf in jit outputs
    from brax.training.acme import running_statistics, specs

    step = jax.jit(lambda s, x: running_statistics.update(s, x))
    stats = step(running_statistics.init_state(specs.Array((3,), jnp.dtype("float32"))), jnp.ones((4, 3)))
    assert stats.std_eps.weak_type
    ck = Checkpointer(tmp_path / "ck")
    ck.save(1, stats)
    restored, _ = ck.restore(stats)
    assert restored.std_eps.weak_type and float(restored.std_eps) == float(stats.std_eps)
    np.testing.assert_array_equal(np.asarray(restored.mean), np.asarray(stats.mean))
    # the same program for the restored state as for the one the update returned: no new compile
    x = jnp.ones((4, 3))
    assert step.lower(restored, x).as_text() == step.lower(stats, x).as_text()


def test_config_diff_and_fields_that_may_differ(tmp_path):
    saved = {"epochs": 300, "sac": {"hidden": [64, 64], "num_envs": 8}, "old": 1}
    now = {"epochs": 400, "sac": {"hidden": [64, 64], "num_envs": 16}, "new": 2}
    assert config_diff(saved, now) == [
        ("epochs", 300, 400), ("new", "<missing>", 2), ("old", 1, "<missing>"), ("sac.num_envs", 8, 16)
    ]  # fmt: skip
    ck = Checkpointer(tmp_path / "ck")
    ck.save(1, _state(), config={"epochs": 300, "sac": {"hidden": [64, 64], "num_envs": 8}})
    ok = {"epochs": 400, "sac": {"hidden": [64, 64], "num_envs": 16}}
    ck.restore(_state(1), expect_config=ok, may_differ=("epochs", "sac.num_envs"))
    with pytest.raises(ConfigMismatchError, match=r"sac\.num_envs: saved 8, now 16"):  # only the named fields
        ck.restore(_state(1), expect_config=ok, may_differ=("epochs",))
    with pytest.raises(ConfigMismatchError, match=r"sac\.hidden"):  # a prefix of a name is no match
        ck.restore(_state(1), expect_config={**ok, "sac": {"hidden": [32], "num_envs": 8}}, may_differ=("epochs", "sac.hid"))
    ck.restore(_state(1), expect_config={**ok, "sac": {"hidden": [32], "num_envs": 16}}, may_differ=("epochs", "sac"))  # a whole group


def test_missing_checkpoint(tmp_path):
    ck = Checkpointer(tmp_path / "none")
    with pytest.raises(CheckpointNotFoundError, match="no checkpoint"):
        ck.restore(_state())
    ck.save(1, _state())
    with pytest.raises(CheckpointNotFoundError, match="step 9"):
        ck.restore(_state(), step=9)


def test_never_overwrites_and_keeps_newest(tmp_path):
    ck = Checkpointer(tmp_path / "ck", max_to_keep=2)
    for s in (1, 2, 3):
        ck.save(s, _state(s))
    assert ck.steps() == [2, 3]
    with pytest.raises(CheckpointError, match="already exists"):
        ck.save(3, _state(0))
    _assert_equal(ck.restore(_state())[0], _state(3))


def test_corrupt_checkpoint_raises_and_older_survive(tmp_path):
    ck = Checkpointer(tmp_path / "ck")
    ck.save(1, _state(1))
    ck.save(2, _state(2))
    for f in Path(tmp_path / "ck" / "2" / "state").rglob("*"):
        if f.is_file() and f.parent.name == "d":
            f.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointCorruptError, match=r"ck/2.*other steps: \[1\], resume from one with --resume-step N"):
        ck.restore(_state())
    # nothing was deleted, and the older one is whole
    assert ck.steps() == [1, 2]
    _assert_equal(ck.restore(_state(), step=1)[0], _state(1))


def test_wrong_structure_is_a_clear_error(tmp_path):
    ck = Checkpointer(tmp_path / "ck")
    ck.save(1, _state())
    bad = _state()._replace(params={"w": jnp.zeros((5, 4)), "b": jnp.zeros(4)})
    with pytest.raises(CheckpointCorruptError, match=r"cannot be restored|other shapes"):
        ck.restore(bad)


def test_module_saved_before_a_field_was_added_or_renamed_still_loads(tmp_path):
    """With ``config_type`` the saved config is read through ``from_dict``: a key renamed and
    moved since (``sac.num_devices`` -> ``sac.data_shards`` -> ``parallel.data_shards``) and
    fields added since (their defaults) still match; a real difference is still refused."""
    import dataclasses

    from remap_jax.config import LowLevelConfig, low_level_preset, to_dict

    cfg = low_level_preset("smoke", "halfcheetah")
    old = to_dict(cfg)
    old["sac"]["num_devices"] = old.pop("parallel")["data_shards"]
    for added in ("update_unroll", "flat_optimizer", "stacked_critics"):
        del old["sac"][added]
    state = {"w": jnp.arange(3.0)}
    with Checkpointer(tmp_path / "ck") as ck:
        ck.save(1, state, config=old)
    with Checkpointer(tmp_path / "ck") as ck:
        with pytest.raises(ConfigMismatchError, match="update_unroll"):  # strict without the type
            ck.restore(state, expect_config=to_dict(cfg))
        got, _ = ck.restore(state, expect_config=to_dict(cfg), config_type=LowLevelConfig)
        np.testing.assert_array_equal(got["w"], [0.0, 1.0, 2.0])
        other = dataclasses.replace(cfg, epochs=cfg.epochs + 1)
        with pytest.raises(ConfigMismatchError, match="epochs"):
            ck.restore(state, expect_config=to_dict(other), config_type=LowLevelConfig)


def test_a_saved_config_with_the_sharding_under_sac_loads_into_the_stages_parallel_config(tmp_path):
    """Configs saved before the stages' ``parallel`` existed have ``sac.data_shards`` and
    ``sac.shard_placement``: they load to the same config as one saved now, in every stage
    that holds both (nested too), a data_shards other than 1 carried over; the saved record is
    left as it was."""
    import copy
    import dataclasses

    from remap_jax.config import (
        LowLevelConfig,
        MetaConfig,
        ParallelConfig,
        PipelineConfig,
        SACRunConfig,
        from_dict,
        get_preset,
        low_level_preset,
        meta_preset,
        normalized,
        sac_run_preset,
        to_dict,
    )

    def saved_before(d: dict) -> dict:
        """``d`` (a stage's config as saved now) as it was saved before the move."""
        d = copy.deepcopy(d)
        par = d.pop("parallel")
        d["sac"] = {**d["sac"], "data_shards": par["data_shards"], "shard_placement": par["placement"]}
        return d

    four = ParallelConfig(data_shards=4, placement="vmap")
    for cls, cfg in ((LowLevelConfig, low_level_preset("smoke", "halfcheetah")), (MetaConfig, meta_preset("smoke"))):
        for par in (ParallelConfig(), four):
            now = dataclasses.replace(cfg, parallel=par)
            old = saved_before(to_dict(now))
            kept = copy.deepcopy(old)
            assert from_dict(cls, old) == now and normalized(cls, old) == to_dict(now), (cls.__name__, par)
            assert old == kept  # read, not rewritten
    run = sac_run_preset("smoke", "simplified")  # no defaults of its own: read onto a base
    assert from_dict(SACRunConfig, saved_before(to_dict(dataclasses.replace(run, parallel=four))), run).parallel == four
    # nested: the pipeline's meta and low-level configs each take their own
    pipe = get_preset("smoke")
    pipe = dataclasses.replace(pipe, meta=dataclasses.replace(pipe.meta, parallel=four))
    old = to_dict(pipe)
    old["meta"], old["low_level"] = saved_before(old["meta"]), saved_before(old["low_level"])
    assert from_dict(PipelineConfig, old) == pipe
    # a saved module of the old layout loads under its new config
    cfg = low_level_preset("smoke", "halfcheetah")
    state = {"w": jnp.arange(3.0)}
    with Checkpointer(tmp_path / "ck") as ck:
        ck.save(1, state, config=saved_before(to_dict(cfg)))
    with Checkpointer(tmp_path / "ck") as ck:
        got, _ = ck.restore(state, expect_config=to_dict(cfg), config_type=LowLevelConfig)
        np.testing.assert_array_equal(got["w"], [0.0, 1.0, 2.0])
        with pytest.raises(ConfigMismatchError, match=r"parallel\.data_shards"):
            ck.restore(state, expect_config=to_dict(dataclasses.replace(cfg, parallel=four)), config_type=LowLevelConfig)


def test_frozen_module_is_found_in_its_folder_or_its_run_dir(tmp_path):
    """``find_record`` takes the module folder itself or the run dir that saved it; a missing,
    truncated or config-less record is a clear error; ``check_config`` names the field."""
    from remap_jax.config import LowLevelConfig, low_level_preset, to_dict

    cfg = low_level_preset("smoke", "halfcheetah")
    spec = FrozenSpec("controller", "controller.json", "trained controller")
    save_frozen(tmp_path / "run" / "controller", spec, _state(), cfg, epochs=7)
    for where in (tmp_path / "run", tmp_path / "run" / "controller"):
        d, rec = find_record(where, spec)
        assert d == tmp_path / "run" / "controller" and rec["epochs"] == 7 and rec["config"] == to_dict(cfg)
    _assert_equal(restore_frozen(d, spec, _state, cfg), _state())
    check_config(rec["config"], to_dict(cfg), "here", LowLevelConfig)
    with pytest.raises(ConfigMismatchError, match=r"^there was made with another config: epochs: saved 2, now 3"):
        check_config(rec["config"], {**to_dict(cfg), "epochs": 3}, "there", LowLevelConfig)
    check_config(rec["config"], {**to_dict(cfg), "epochs": 3}, "there", LowLevelConfig, may_differ=("epochs",))
    with pytest.raises(CheckpointNotFoundError, match=r"no trained controller in .*empty.*controller\.json.*controller/"):
        find_record(tmp_path / "empty", spec)
    (d / "controller.json").write_text('{"config": {"epochs"')
    with pytest.raises(CheckpointCorruptError, match="unreadable"):
        find_record(d, spec)
    (d / "controller.json").write_text('{"epochs": 7}')
    with pytest.raises(CheckpointCorruptError, match="holds no config"):
        restore_frozen(d, spec, _state, cfg)


def test_run_chunks_counts_wall_time_over_a_resumed_run(tmp_path):
    """The logged ``wall_s`` of a resumed run goes on from the seconds its checkpoint recorded
    (here 1000 s, written by hand), which ``resume_state`` hands on; ``--max-wall-s`` stays a
    budget of this process."""
    import json

    from remap_jax.runs.driver import resume_state, run_chunks
    from remap_jax.runs.runlog import RunDir

    ck = Checkpointer(tmp_path / "ck")
    ck.save(2, _state(), config={"a": 1}, wall_s=1000.0)
    assert ck.meta()[1]["wall_s"] == 1000.0 and ck.meta(2)[0] == 2
    assert resume_state(ck, _state(), {"a": 1}, resume=False)[1:] == (0, 0.0)
    resumed = resume_state(ck, _state(), {"a": 1}, resume=True)
    assert (resumed.step, resumed.wall_s, int(resumed.state.step)) == (2, 1000.0, 17)

    def chunk(state, c):
        return state._replace(step=state.step + 1), {"loss": float(c)}

    with RunDir(tmp_path / "run", {"a": 1}, tensorboard=False) as rd:
        state, done = run_chunks(resumed.state, chunk, n_chunks=4, start=resumed.step // 2, rd=rd, ck=ck, config={"a": 1},
                                 steps_per_chunk=2, wall_s=resumed.wall_s, max_wall_s=60.0, checkpoint_every=1)  # fmt: skip
    rows = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert done == 4 and [r["step"] for r in rows] == [4, 6, 8] and int(state.step) == 17 + 3
    assert all(1000.0 < r["wall_s"] < 1060.0 for r in rows)
    assert all(ck.meta(s)[1]["wall_s"] >= 1000.0 for s in (4, 6, 8))
    assert resume_state(ck, _state(), {"a": 1}, resume=True).wall_s == ck.meta(8)[1]["wall_s"]
    with pytest.raises(CheckpointNotFoundError, match="no checkpoint step 5"):
        ck.meta(5)
    # a run that starts at a later chunk with no wall time handed on (--continue-from) counts from 0 s
    with RunDir(tmp_path / "next", {"a": 1}, tensorboard=False) as rd:
        run_chunks(_state(), chunk, n_chunks=2, start=1, rd=rd, ck=Checkpointer(tmp_path / "ck2"), config={"a": 1})
    assert json.loads((tmp_path / "next" / "metrics.jsonl").read_text())["wall_s"] < 60.0


def test_a_field_missing_from_a_nested_saved_config_takes_its_parent_fields_default():
    """A meta config saved before ``sac.prefill_policy`` existed reads back with the meta
    stage's own default for it ("initial", what those runs did), not SACConfig's ("uniform")."""
    from remap_jax.config import MetaConfig, from_dict, meta_preset, to_dict

    old = to_dict(meta_preset("smoke"))
    del old["sac"]["prefill_policy"]
    assert from_dict(MetaConfig, old) == meta_preset("smoke")
    assert from_dict(MetaConfig, old).sac.prefill_policy == "initial"


def test_errors_a_user_causes_are_one_line_and_exit_code_2(tmp_path, capsys, monkeypatch):
    """main_guard: a config, run-folder, checkpoint or divergence error is one line on stderr
    and rc 2; REMAP_JAX_DEBUG=1 raises it with its traceback; other errors pass through.  A
    --resume into a folder without a run is refused before the folder is made."""
    from remap_jax.checkpoint import CheckpointCorruptError
    from remap_jax.cli import DEBUG_ENV, main_guard
    from remap_jax.config import ConfigError
    from remap_jax.runs.driver import DivergedError
    from remap_jax.runs.runlog import RunDir, RunDirError

    monkeypatch.delenv(DEBUG_ENV, raising=False)
    long_spec = "x" * 5000
    cases = [ConfigError("sac.gamma", 1.5, "a number in [0, 1)"), RunDirError("runs/a already holds a run"),
             CheckpointCorruptError(f"checkpoint step 8 in runs/a is corrupt: {long_spec}\nmore lines"),
             DivergedError("train: critic_loss is nan at step 40")]  # fmt: skip
    for err in cases:

        def main(argv, err=err):
            raise err

        with pytest.raises(SystemExit) as exit_:
            main_guard(main)
        assert exit_.value.code == 2
        line = capsys.readouterr().err
        assert line.count("\n") == 1 and line.startswith("error: ") and str(err).splitlines()[0][:100] in line
        assert len(line) < 500 and DEBUG_ENV in line
    monkeypatch.setenv(DEBUG_ENV, "1")
    with pytest.raises(DivergedError):
        main_guard(lambda argv: (_ for _ in ()).throw(cases[-1]))
    monkeypatch.delenv(DEBUG_ENV)
    with pytest.raises(KeyError):  # a bug is not a user's error: its traceback stays
        main_guard(lambda argv: {}["missing"])

    with pytest.raises(RunDirError, match="holds no run"):
        RunDir(tmp_path / "typo", {"a": 1}, resume=True, tensorboard=False)
    assert not (tmp_path / "typo").exists()


def test_a_resumed_run_logs_each_step_once(tmp_path):
    """A run killed after its checkpoint at step 4 had logged steps 2..8; resumed from step 4 its
    metrics.jsonl holds 2, 4 (the first run's) and 6, 8 (the resume's), each once (TensorBoard
    hides the dropped steps by its writer's ``purge_step``)."""
    import json

    from remap_jax.runs.driver import run_chunks
    from remap_jax.runs.runlog import RunDir

    with RunDir(tmp_path / "run", {"a": 1}) as rd:
        for s in (2, 4, 6, 8):
            rd.log(s, loss=-1.0)

    def chunk(state, c):
        return state, {"loss": float(c)}

    with RunDir(tmp_path / "run", {"a": 1}, resume=True) as rd:
        run_chunks(_state(), chunk, n_chunks=4, start=2, rd=rd, ck=Checkpointer(tmp_path / "ck"), config={"a": 1}, steps_per_chunk=2)
        assert rd.cut_after(100) == 0  # nothing after the end
    rows = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert [(r["step"], r["loss"]) for r in rows] == [(2, -1.0), (4, -1.0), (6, 2.0), (8, 3.0)]
    assert any((tmp_path / "run" / "tb").iterdir())  # TensorBoard went on (its writer reopened with purge_step=5)


def test_after_runs_only_for_chunks_whose_losses_are_finite(tmp_path):
    """``run_chunks(after=...)`` (where a run exports its modules) runs after each chunk whose
    ``finite_keys`` values are finite, and not for the chunk that diverges: the run raises
    DivergedError naming the key and step, and the last export stays the one of chunk 1."""
    from remap_jax.errors import DivergedError
    from remap_jax.runs.driver import run_chunks
    from remap_jax.runs.runlog import RunDir

    losses, exported = [1.0, 0.5, float("nan"), 0.2], []

    def chunk(state, c):
        return state, {"loss": losses[c]}

    with RunDir(tmp_path / "run", {"a": 1}) as rd, pytest.raises(DivergedError, match="loss is nan at step 6"):
        run_chunks(_state(), chunk, n_chunks=4, start=0, rd=rd, ck=Checkpointer(tmp_path / "ck"), config={"a": 1}, steps_per_chunk=2,
                   finite_keys=("loss",), after=lambda st, c: exported.append(c))  # fmt: skip
    assert exported == [0, 1]


def test_progress_lines_name_the_metrics_one_line_per_chunk_in_a_log(tmp_path, capsys):
    """Output that is not a terminal (pytest's capture, a log file) gets one plain line per
    chunk as it happens, with the chunk's reward and tracking error (a group's: the mean over
    its members)."""
    from remap_jax.runs.driver import progress_summary, run_chunks
    from remap_jax.runs.runlog import RunDir

    group = {"a_s0/reward": -1.0, "a_s1/reward": -2.0, "a_s0/tracking_error": 0.5, "a_s1/tracking_error": 0.25, "a_s0/alpha": 0.1}
    assert progress_summary(group) == "reward -1.5 (mean of 2)  tracking_error 0.375 (mean of 2)"
    assert progress_summary({"loss": 2.0, "episode_return": -674.376}) == "episode_return -674.4  loss 2"
    assert progress_summary({"alpha": 0.1}) == ""

    def chunk(state, c):
        return state, {"reward": float(c), "critic_loss": 10.0 / (c + 1)}

    with RunDir(tmp_path / "run", {"a": 1}) as rd:
        run_chunks(_state(), chunk, n_chunks=3, start=0, rd=rd, ck=Checkpointer(tmp_path / "ck"), config={"a": 1}, steps_per_chunk=5,
                   desc="sac")  # fmt: skip
    lines = [line for line in capsys.readouterr().out.splitlines() if line.startswith("sac: ")]
    assert [line.split("s  ")[0].rsplit(" ", 1)[0] for line in lines] == ["sac: 1/3 step 5", "sac: 2/3 step 10", "sac: 3/3 step 15"]
    assert lines[-1].endswith("reward 2  critic_loss 3.333")
