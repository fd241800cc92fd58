"""The command lines as a user meets them: ``--help`` with every override and its range, bad
input refused in one line with rc 2 before anything is written, a run never changed by a second
command, ``--resume-step`` past a corrupt checkpoint, and a killed CLI run that resumes to the
numbers of an uninterrupted one."""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from remap_jax import cli

ROOT = Path(__file__).resolve().parent.parent
SMOKE = ["--preset", "smoke", "--env", "simplified"]


def _snapshot(path: Path) -> dict[str, str]:
    """Every file under ``path`` and a hash of its bytes."""
    return {str(f.relative_to(path)): hashlib.sha256(f.read_bytes()).hexdigest() for f in sorted(path.rglob("*")) if f.is_file()}


def _guarded(module, argv: list[str], monkeypatch, capsys) -> tuple[int, str]:
    """``module``'s command line as its ``__main__`` runs it (:func:`cli.main_guard`): the exit
    code and stderr."""
    monkeypatch.setattr(sys, "argv", [f"{module.__name__}.py", *argv])
    monkeypatch.delenv(cli.DEBUG_ENV, raising=False)
    capsys.readouterr()
    code = 0
    try:
        cli.main_guard(module.main)
    except SystemExit as e:
        code = e.code
    return code, capsys.readouterr().err


def test_help_lists_every_override_with_its_value_type_and_range_and_the_presets(tmp_path, capsys):
    """``--help`` (also after overrides, which it then shows applied) lists each config field as
    its tyro flag with its type, its value under the preset and the range its validator allows,
    and a line per preset; it writes nothing (``--out`` may be left out)."""
    import pipeline
    import sac_train

    from remap_jax.config import PRESETS, SACConfig, get_preset, low_level_preset

    with pytest.raises(SystemExit) as done:
        sac_train.main(["--env", "hopper", "--sac.batch-size", "48", "--help"])
    assert done.value.code == 0
    text = capsys.readouterr().out
    assert "--sac.batch-size int = 48  [an integer > 0" in text  # the override given, applied
    assert "--sac.num-atoms int = 0  [0 (a scalar critic) or an integer >= 2 (C51 atoms)]" in text
    assert "--env.name str = 'hopper'  [one of ('simplified', 'hopper'" in text
    assert "--parallel.placement Placement = 'devices'  [one of ('devices', 'vmap')]" in text
    assert "--env.observe-x/--env.no-observe-x bool = True\n" in text and "--resume-step N" in text
    assert all(f"  {name:<6} " in text for name in PRESETS)
    flags = {line.split()[0].split("/")[0] for line in text.splitlines() if line.startswith("    --sac.")}
    assert flags == {"--sac." + f.replace("_", "-") for f in SACConfig.__dataclass_fields__}
    # the pipeline: its stages' fields under their own heads, the cpu preset's values
    with pytest.raises(SystemExit):
        pipeline.main(["--help"])
    text = capsys.readouterr().out
    cpu = low_level_preset("cpu", "hopper")
    assert "  low_level.sac:\n" in text and f"--low-level.sac.batch-size int = {cpu.sac.batch_size}  [" in text
    assert f"--deploy.seeds int = {get_preset('cpu').deploy.seeds}  [an integer > 0" in text
    assert "--low-level.curriculum.perf-switch-prob float = " in text and "[a probability in [0, 1]]" in text
    # a program with required flags answers without them: it names them, and shows the config of
    # the first choice of --agent (of Walker2d's, when given)
    import low_level_train

    for argv, body in ((["--help"], "hopper"), (["--agent", "walker2d", "--help"], "walker2d")):
        with pytest.raises(SystemExit):
            low_level_train.main(argv)
        text = capsys.readouterr().out
        assert "required for a run: --agent\n" in text and f"--env.name str = '{body}'" in text
        assert ("--agent hopper and the overrides given" in text) == (body == "hopper")
    assert not any(tmp_path.iterdir())


BAD_INPUTS = [
    # (script, argv after --out, a fragment of the one-line message)
    ("sac_train", [*SMOKE, "--sac.batch-size", "0"], "sac.batch_size` = 0 is invalid: allowed an integer > 0"),
    ("sac_train", [*SMOKE, "--env.horizon", "3000000000"], "below 2**31"),
    ("sac_train", [*SMOKE, "--parallel.data-shards", "3", "--sac.num-envs", "6", "--sac.batch-size", "6", "--sac.replay-size", "600"], "data_shards"),
    ("sac_train", [*SMOKE, "--hp", "gamma=1.5"], "gamma a finite number in [0, 1)"),
    ("sac_train", [*SMOKE, "--hp", "learning_rate=1e-3"], "name one of ('lr_actor'"),
    ("sac_train", [*SMOKE, "--max-wall-s", "-5"], "max_wall_s"),
    ("sac_train", [*SMOKE, "--resume-step", "-1"], "resume_step"),
    ("sac_train", [*SMOKE, "--total-steps", "25"], "a multiple of chunk_steps"),
    ("sac_train", [*SMOKE, "--sac.policy-delay", "3", "--sac.grad-updates-per-step", "2"], "policy_delay"),
    ("sac_train", [*SMOKE, "--sac.replay-size", "8"], "sac.replay_size"),
    ("sweep", [*SMOKE, "--grid", "gamma=1.5"], "gamma a finite number in [0, 1)"),
    ("sweep", [*SMOKE, "--grid", "lr_critic=fast"], "comma-separated numbers"),
    ("meta_train", ["--preset", "smoke", "--hp", "lr_vae=-1"], "lr_vae a finite number in"),
    ("meta_train", ["--preset", "smoke", "--env.horizon", "4", "--context-len", "8"], "context_len"),
    ("meta_train", ["--preset", "smoke", "--dpmm.gmm-k", "99"], "dpmm.gmm_k"),
    ("low_level_train", ["--agent", "hopper", "--preset", "smoke", "--curriculum.perf-switch-prob", "1.5"], "a probability in [0, 1]"),
    ("low_level_train", ["--agent", "hopper", "--preset", "smoke", "--max-env-steps", "-1"], "max_env_steps"),
    ("low_level_train", ["--agent", "hopper", "--preset", "smoke", "--continue-from", "/nonexistent/run"], "/nonexistent/run"),
    ("low_level_group", ["--agents", "hopper", "--preset", "smoke", "--seeds", "0"], "seeds"),
    ("deploy_eval", ["--agent", "hopper", "--meta", "checkpoints/meta", "--low", "checkpoints/hopper", "--preset", "smoke", "--targets", "1", "2", "3"], "targets"),
    ("deploy_eval", ["--agent", "hopper", "--meta", "/nonexistent/meta", "--low", "checkpoints/hopper", "--preset", "smoke"], "/nonexistent/meta"),
    ("deploy_eval", ["--agent", "hopper", "--meta", "checkpoints/meta", "--low", "checkpoints/hopper", "--preset", "smoke", "--seeds", "0"], "deploy.seeds` = 0"),
    ("pipeline", ["--preset", "smoke", "--agents", "hopper", "--low", "ant=checkpoints/ant"], "AGENT one of --agents"),
    ("pipeline", ["--preset", "smoke", "--agents", "hopper", "--meta", "/nonexistent/meta"], "/nonexistent/meta"),
]  # fmt: skip


@pytest.mark.parametrize(("script", "argv", "message"), BAD_INPUTS, ids=[f"{s}-{i}" for i, (s, _, _) in enumerate(BAD_INPUTS)])
def test_bad_input_is_one_line_rc_2_and_writes_nothing(script, argv, message, tmp_path, monkeypatch, capsys):
    """Each bad input of the command lines is refused with one line that names the problem,
    exit code 2 and no traceback, before the run directory exists; an ``--out`` that already
    holds files keeps them unchanged."""
    import importlib

    module = importlib.import_module(script)
    monkeypatch.chdir(ROOT)  # the committed modules' relative paths
    fresh, used = tmp_path / "fresh", tmp_path / "used"
    used.mkdir()
    (used / "notes.txt").write_text("a user's file")
    for out in (fresh, used):
        before = _snapshot(out) if out.exists() else None
        code, err = _guarded(module, ["--out", str(out), *argv], monkeypatch, capsys)
        assert code == 2, (script, argv, err[-2000:])
        lines = [line for line in err.splitlines() if line.strip()]
        assert len(lines) == 1 and lines[0].startswith("error: ") and message in lines[0], (script, err[-2000:])
        assert (_snapshot(out) if out.exists() else None) == before, script


def test_resume_on_a_folder_without_a_run_is_refused_and_leaves_it_empty(tmp_path, monkeypatch, capsys):
    import sac_train

    empty = tmp_path / "empty"
    empty.mkdir()
    code, err = _guarded(sac_train, ["--out", str(empty), *SMOKE, "--resume"], monkeypatch, capsys)
    assert code == 2 and "holds no run (no config.json)" in err and not any(empty.iterdir())


def test_a_second_command_into_a_finished_run_changes_none_of_its_files(tmp_path, monkeypatch, capsys):
    """A training run, then the same command, a differing resume and a sweep into its folder:
    each is refused in one line (rc 2) and every file of the first run keeps its bytes."""
    import sac_train
    import sweep

    out = tmp_path / "run"
    sac_train.main(["--out", str(out), *SMOKE])
    before = _snapshot(out)
    assert {"config.json", "metrics.jsonl", "hparams.json"} <= set(before)
    for module, argv, message in [
        (sac_train, [*SMOKE], "already holds a run"),
        (sac_train, [*SMOKE, "--resume", "--total-steps", "40"], "differs"),
        (sac_train, [*SMOKE, "--resume", "--hp", "tau=0.01"], "differs"),
        (sweep, [*SMOKE, "--grid", "tau=0.01"], "already holds a run"),
    ]:
        code, err = _guarded(module, ["--out", str(out), *argv], monkeypatch, capsys)
        assert code == 2 and message in err, (argv, err)
        assert _snapshot(out) == before, argv


def _metric_rows(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]


TRAINED = ("critic_loss", "actor_loss", "alpha", "eval_return", "env_steps", "grad_steps")


def test_resume_step_goes_on_from_an_older_checkpoint_when_the_newest_is_corrupt(tmp_path, monkeypatch, capsys):
    """The newest checkpoint corrupted: ``--resume`` names its step and points to
    ``--resume-step``; ``--resume-step 20`` restores step 20, sets the newer checkpoints aside
    (nothing deleted), logs each step once and ends with the numbers of the run as it first went."""
    import sac_train

    out = tmp_path / "run"
    argv = ["--out", str(out), *SMOKE, "--total-steps", "40", "--checkpoint-every", "1"]
    first = sac_train.main(argv)
    rows = _metric_rows(out)
    assert [r["step"] for r in rows] == [10, 20, 30, 40]
    for f in (out / "checkpoints" / "40" / "state").rglob("*"):
        if f.is_file() and f.parent.name == "d":
            f.write_bytes(b"not a checkpoint")
    code, err = _guarded(sac_train, [*argv, "--resume"], monkeypatch, capsys)
    assert code == 2 and "checkpoint step 40" in err and "--resume-step" in err
    code, err = _guarded(sac_train, [*argv, "--resume-step", "15"], monkeypatch, capsys)
    assert code == 2 and "no checkpoint step 15" in err and "[20, 30, 40]" in err
    again = sac_train.main([*argv, "--resume-step", "20"])
    assert sorted(p.name for p in (out / "checkpoints_set_aside").iterdir()) == ["30", "40"]
    assert sorted(int(p.name) for p in (out / "checkpoints").iterdir() if p.name.isdigit()) == [20, 30, 40]
    again_rows = _metric_rows(out)
    assert [r["step"] for r in again_rows] == [10, 20, 30, 40]
    for a, b in zip(rows, again_rows, strict=True):
        assert {k: a[k] for k in TRAINED} == {k: b[k] for k in TRAINED}
    assert again["eval_return"] == first["eval_return"] and again["eval_tracking_error"] == first["eval_tracking_error"]


def test_a_cli_run_killed_after_a_checkpoint_resumes_to_the_numbers_of_an_uninterrupted_run(tmp_path):
    """``sac_train.py`` with the observation normaliser on, as a subprocess, killed (SIGKILL)
    once it has written a checkpoint; the same command with ``--resume`` (a subprocess too)
    ends with the metrics, evaluation and each step logged once, as an uninterrupted run."""
    argv = [*SMOKE, "--total-steps", "600", "--checkpoint-every", "2", "--sac.normalize-observations"]
    script = str(ROOT / "experiments" / "sac_train.py")
    env = {**os.environ, "PYTHONPATH": f"{ROOT}{os.pathsep}{ROOT / 'experiments'}"}

    def command(out: Path, *extra: str) -> list[str]:
        return [sys.executable, script, "--out", str(out), *argv, *extra]

    killed = tmp_path / "killed"
    proc = subprocess.Popen(command(killed), env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True)
    try:
        deadline = time.monotonic() + 300
        while not any(p.name.isdigit() for p in (killed / "checkpoints").glob("*")):
            assert proc.poll() is None, proc.stderr.read().decode()[-2000:]
            assert time.monotonic() < deadline, "no checkpoint within 300 s"
            time.sleep(0.02)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    assert proc.returncode == -signal.SIGKILL
    saved = sorted(int(p.name) for p in (killed / "checkpoints").glob("*") if p.name.isdigit())
    assert saved and saved[-1] < 600  # killed mid-run
    resumed = subprocess.run(command(killed, "--resume"), env=env, capture_output=True, text=True, timeout=600)
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    whole = tmp_path / "whole"
    uninterrupted = subprocess.run(command(whole), env=env, capture_output=True, text=True, timeout=600)
    assert uninterrupted.returncode == 0, uninterrupted.stderr[-2000:]
    a, b = _metric_rows(killed), _metric_rows(whole)
    assert [r["step"] for r in a] == [r["step"] for r in b] == list(range(10, 601, 10))
    for ra, rb in zip(a, b, strict=True):
        np.testing.assert_allclose([ra[k] for k in TRAINED], [rb[k] for k in TRAINED], rtol=1e-6, err_msg=str(ra["step"]))
    # the summaries' numbers (steps, env steps, final evaluation) are equal
    ends = [done.stdout.strip().splitlines()[-1].split(f"{out}: ", 1) for done, out in ((resumed, killed), (uninterrupted, whole))]
    assert all(len(e) == 2 for e in ends) and json.loads(ends[0][1]) == json.loads(ends[1][1])


PROGRAMS = sorted(f.stem for f in (ROOT / "experiments").glob("*.py"))


def test_help_and_bad_input_answer_before_jax_loads():
    """The config and CLI modules import no JAX, brax or MuJoCo (``envs`` loads its modules on
    first use), and every program imports its run only after its command line is read:
    ``--help`` (also without the flags a run requires) and a bad value end (rc 0, rc 2) with
    JAX never loaded."""
    light = "import sys, remap_jax.config, remap_jax.cli, remap_jax.errors, remap_jax.report, remap_jax.paper, envs.config; print(sorted({'jax', 'brax', 'mujoco'} & set(sys.modules)))"
    done = subprocess.run([sys.executable, "-c", light], capture_output=True, text=True, timeout=120, check=True, cwd=ROOT)
    assert done.stdout.split() == ["[]"]
    assert len(PROGRAMS) >= 20
    cases = [(name, ["--help"], 0) for name in PROGRAMS]
    cases += [("sac_train", ["--out", "/nonexistent/x", "--sac.batch-size", "0"], 2), ("meta_train", ["--out", "/nonexistent/x", "--hp", "lr_vae=-1"], 2),
              ("low_level_train", ["--agent", "ant", "--out", "/nonexistent/x", "--epochs", "0"], 2)]  # fmt: skip
    for name, argv, code in cases:
        script = (f"import runpy, sys; sys.argv = ['{name}.py', *{argv!r}]\n"
                  f"try:\n    runpy.run_path('experiments/{name}.py', run_name='__main__')\n"
                  "except SystemExit as e:\n    print('exit', e.code)\n"
                  "print('jax' in sys.modules)")  # fmt: skip
        done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120, cwd=ROOT,
                              env={**os.environ, "PYTHONPATH": f"{ROOT}{os.pathsep}{ROOT / 'experiments'}"})  # fmt: skip
        assert done.stdout.splitlines()[-2:] == [f"exit {code}", "False"], (name, argv, done.stdout[-500:], done.stderr[-1000:])
        if code == 0:
            assert done.stdout.startswith(f"usage: {name}.py"), (name, done.stdout[:300])


def test_overrides_never_read_the_config_classes_source(monkeypatch):
    """tyro would read field help from the config classes' comments through ``inspect.getsource``
    and ``ast.parse``, which CPython 3.11 (python/cpython#106905) fails with a SystemError while
    other threads run (it failed a CI run twice): the overrides are applied with no source read,
    to the values tyro gives when it may read it."""
    import inspect

    import tyro

    from remap_jax.config import sac_run_preset

    base = sac_run_preset("smoke", "hopper")
    argv = ["--sac.batch-size", "64", "--env.horizon", "40", "--sac.hidden", "8", "8"]
    want = tyro.cli(type(base), default=base, args=argv)

    def refuse(obj, *a, **k):
        raise SystemError(f"AST constructor recursion depth mismatch (source of {obj} read)")

    monkeypatch.setattr(inspect, "getsource", refuse)
    monkeypatch.setattr(inspect, "getsourcelines", refuse)
    monkeypatch.setattr(inspect, "findsource", refuse)
    cfg = cli._overrides(base, argv, "sac_train.py")
    assert cfg == want and cfg.sac.batch_size == 64 and cfg.env.horizon == 40 and cfg.sac.hidden == (8, 8)


def test_programs_are_parse_and_call_and_no_code_edits_the_import_path():
    """The experiment files are parse-and-call: each calls its run, ``remap_jax/runs/<name>.py``,
    and defines nothing but its command line (``main``, and ``parse*`` helpers that read it);
    none imports another (what they share lives in ``remap_jax``); and neither they, the package
    nor the tests edit the interpreter's import path (pytest's ``pythonpath`` setting puts
    experiments/ on it for the tests)."""
    import ast

    programs = set(PROGRAMS)
    for path in sorted((ROOT / "experiments").glob("*.py")):
        tree = ast.parse(path.read_text())
        imported = {a.name.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
        froms = [n for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module and not n.level]
        modules = {n.module for n in froms} | {f"{n.module}.{a.name}" for n in froms for a in n.names}
        imported |= {m.split(".")[0] for m in modules}
        assert not imported & programs, (path.name, imported & programs)
        run = f"remap_jax.runs.{path.stem}"
        assert (ROOT / "remap_jax" / "runs" / f"{path.stem}.py").is_file() and run in modules, (path.name, "calls no run of its name")
        defs = [n.name for n in tree.body if isinstance(n, ast.FunctionDef | ast.ClassDef)]
        assert all(d == "main" or d.startswith("parse") for d in defs), (path.name, defs)
    for folder in ("experiments", "remap_jax", "envs", "tests"):
        for path in (ROOT / folder).rglob("*.py"):
            uses = [n.lineno for n in ast.walk(ast.parse(path.read_text()))
                    if isinstance(n, ast.Attribute) and n.attr == "path" and isinstance(n.value, ast.Name) and n.value.id == "sys"]  # fmt: skip
            assert not uses, (path, uses)
