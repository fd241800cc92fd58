"""A saved controller on explicit commands, as ``experiments/eval_controller.py`` runs it: the
fixed-command test (:func:`remap_jax.low_level.evaluate_on_commands`) held or switching,
``eval_commands.json`` and the tracking plot."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import jax

from remap_jax import plots
from remap_jax.config import ConfigError
from remap_jax.low_level import TEST_COMMANDS, controller_record, evaluate_on_commands, load_saved_controller, make_low_level_eval
from remap_jax.report import write_json
from remap_jax.runs.runlog import device_name

RESULT = "eval_commands.json"


def evaluate(low: str | Path, out: Path, commands: Sequence[tuple[str, float]] | None = None, switch_every: int = 0,
             steps: int = 400, episodes: int = 8, seed: int = 0) -> dict:  # fmt: skip
    """Evaluate the controller at ``low`` (a ``controller/`` or its run dir) on ``commands``
    (``(task, target)`` pairs; default :data:`TEST_COMMANDS`), ``episodes`` deterministic episodes
    of ``steps`` steps each, held or one command every ``switch_every`` steps; writes
    ``out/eval_commands.json`` and ``out/command_tracking.png``.  Bad input and an ``out`` that
    holds an evaluation are refused before anything is built."""
    commands = TEST_COMMANDS if commands is None else tuple(commands)
    for name, value in (("steps", steps), ("episodes", episodes)):
        if value <= 0:
            raise ConfigError(name, value, "an integer > 0")
    if switch_every < 0:
        raise ConfigError("switch_every", switch_every, "0 (held) or a number of steps > 0")
    if (out / RESULT).exists():
        raise ConfigError("out", str(out), f"a folder without {RESULT} (nothing saved is overwritten)")
    directory, record = controller_record(low)  # a missing controller is refused before anything is built
    cfg, agent = load_saved_controller(directory, record)
    prog = make_low_level_eval(cfg, len(commands) * episodes, steps)
    report, rollout = evaluate_on_commands(prog, agent, commands, steps, episodes, switch_every, jax.random.PRNGKey(seed))
    result = {"controller": str(directory), "agent": cfg.env.name, "env_steps": record.get("env_steps"), "epochs": record.get("epochs"),
              "seed": seed, "device": device_name(), **report}  # fmt: skip
    write_json(out / RESULT, result)
    dt = float(prog.stack.unwrapped.dt)
    plots.command_tracking(
        rollout, out / "command_tracking.png", dt=dt, title=f"{cfg.env.name}: {', '.join(f'{n}={t:g}' for n, t in commands[:4])}"
    )
    for name, row in report["commands"].items():
        last = row["abs_error_last100"]
        print(f"{name:24s} mean {row['abs_error_mean'] or float('nan'):7.3f}  last100 {last if last is not None else float('nan'):7.3f}"
              f"  (bar {row['tolerance']})  fall {row['fall_rate']:.2f}")  # fmt: skip
    print(f"within tolerance: {report['within_tolerance']}  score {report['score']:.2f}  -> {out / RESULT}")
    return result
