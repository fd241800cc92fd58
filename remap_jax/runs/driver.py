"""The Python side of every training program: run a jitted chunk function over and over,
log each chunk to ``metrics.jsonl`` / TensorBoard, show progress, checkpoint with orbax, stop
(after a checkpoint) before ``--max-wall-s`` runs out, and resume from the newest checkpoint.

The jitted programs themselves stay pure (``make_train(cfg) -> train(key, hparams)``); this
module only decides how often Python gets control back.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, NamedTuple

from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from remap_jax.checkpoint import Checkpointer, check_config, config_diff
from remap_jax.config import CONTINUE_MAY_DIFFER, normalized, to_dict
from remap_jax.errors import DivergedError
from remap_jax.report import json_ready, write_json
from remap_jax.runs.runlog import RunDir


class Resumed(NamedTuple):
    """Where a run starts: its state, the step it is at, and the wall seconds already spent."""

    state: Any
    step: int
    wall_s: float


def resume_state(ck: Checkpointer, state: Any, config: dict, resume: bool, step: int | None = None) -> Resumed:
    """The newest checkpoint (state, step and the ``wall_s`` it recorded) when resuming (it
    must have been written by the same config), else the fresh ``state`` at step 0 and 0 s.
    ``step`` (``--resume-step``): that checkpoint instead of the newest, which must exist; once
    it is restored, the newer ones are set aside (:meth:`Checkpointer.set_aside_after`).
    Hand ``wall_s`` on to :func:`run_chunks`, so the logged wall time counts the whole run
    (it also cuts the log back to the step resumed from)."""
    if step is not None:
        state, meta = ck.restore(state, step=step, expect_config=config)
        for moved in ck.set_aside_after(step):
            print(f"--resume-step {step}: checkpoint {moved.name} set aside in {moved.parent}", flush=True)
        return Resumed(state, int(meta["step"]), float(meta.get("wall_s", 0.0)))
    if resume and ck.latest_step() is not None:
        state, meta = ck.restore(state, expect_config=config)
        return Resumed(state, int(meta["step"]), float(meta.get("wall_s", 0.0)))
    return Resumed(state, 0, 0.0)


CONTINUED_FROM = "continued_from.json"


def check_continuation(source: str | Path, record: dict, cfg: Any) -> None:
    """Refuse (:class:`~remap_jax.checkpoint.ConfigMismatchError`, naming the fields) to go on
    under ``cfg`` from the saved module in ``source`` (its ``record``) when they differ in a
    field outside :data:`~remap_jax.config.CONTINUE_MAY_DIFFER`.  The programs call it before
    they make the run dir, so a refused ``--continue-from`` leaves nothing behind."""
    check_config(record["config"], to_dict(cfg), f"--continue-from {source}", type(cfg), CONTINUE_MAY_DIFFER)


def record_continuation(out: str | Path, source: str | Path, record: dict, cfg: Any) -> dict:
    """Note in ``out/continued_from.json`` that the run went on from the saved module in
    ``source`` (its ``record``: epochs, env steps, config) under ``cfg``: where from, and the
    config fields that changed (``{field: [saved, now]}``, only those of
    :data:`~remap_jax.config.CONTINUE_MAY_DIFFER`, the loader refuses others).  Returns the note."""
    saved = normalized(type(cfg), record["config"])
    changed = {k: [a, b] for k, a, b in config_diff(json_ready(saved), json_ready(to_dict(cfg)))}
    note = {"from": str(source), "epochs": int(record["epochs"]), "env_steps": int(record["env_steps"]), "changed": changed}
    write_json(Path(out) / CONTINUED_FROM, note)
    return note


def continuation(out: str | Path) -> dict | None:
    """What :func:`record_continuation` wrote in ``out``, or ``None`` for a run from scratch."""
    path = Path(out) / CONTINUED_FROM
    return json.loads(path.read_text()) if path.exists() else None


# what a progress line shows of a chunk's metrics, in this order where present, at most
# four (the members of a group, "<member>/<key>": their mean)
PROGRESS_KEYS = ("episode_return", "return", "reward", "tracking_error", "task_accuracy", "critic_loss", "loss")


def progress_summary(metrics: Mapping[str, Any], keys: tuple[str, ...] = PROGRESS_KEYS, most: int = 4) -> str:
    """``"reward -1.25  tracking_error 0.421 ..."``: the first ``most`` of ``keys`` found in
    ``metrics`` (a key or ``<member>/<key>``, averaged over the members)."""
    parts = []
    for k in keys:
        vals = [float(v) for n, v in metrics.items() if n == k or n.endswith("/" + k)]
        if vals:
            mean = sum(vals) / len(vals)
            parts.append(f"{k} {mean:.4g}" + (f" (mean of {len(vals)})" if len(vals) > 1 else ""))
        if len(parts) == most:
            break
    return "  ".join(parts)


def run_chunks(
    state: Any,
    chunk_fn: Callable[[Any, int], tuple[Any, dict[str, float]]],
    *,
    n_chunks: int,
    start: int,
    rd: RunDir,
    ck: Checkpointer,
    config: dict,
    steps_per_chunk: int = 1,
    wall_s: float = 0.0,
    max_wall_s: float | None = None,
    checkpoint_every: int = 10,
    desc: str = "train",
    finite_keys: tuple[str, ...] = (),
    extra: Callable[[Any], dict[str, Any]] | None = None,
    stop: Callable[[Any], bool] | None = None,
    after: Callable[[Any, int], None] | None = None,
) -> tuple[Any, int]:
    """Chunks ``start .. n_chunks - 1`` of ``chunk_fn(state, chunk_index) -> (state, metrics)``.

    Steps (the log's and the checkpoints') count ``steps_per_chunk`` per chunk; ``start`` is a
    chunk index (a restored step // steps_per_chunk).  Each chunk's metrics (Python numbers) go
    to ``rd.log`` with the wall time; the state is checkpointed every ``checkpoint_every``
    chunks, at the end, and before ``max_wall_s`` (this process's seconds) runs out.  The logged
    wall time goes on from ``wall_s`` (a resumed run's :attr:`Resumed.wall_s`; 0 for a fresh
    run or one that goes on from a saved module), so it counts the whole run; rows logged after
    ``start`` by a killed run are dropped first (:meth:`RunDir.cut_after`).  A non-finite
    value under ``finite_keys`` raises :class:`DivergedError` without checkpointing the bad
    state.  ``extra(state)`` adds values (e.g. env steps) to the checkpoint's metadata;
    ``stop(state)`` ends the run early (after a checkpoint), e.g. once a curriculum has run its
    epochs.  ``after(state, chunk_index)`` runs once the chunk has passed that check (e.g. the
    exports of a run's modules: a diverged chunk never overwrites them).  Returns
    ``(state, chunks_done)``.
    """
    t0 = time.perf_counter() - wall_s
    limit = None if max_wall_s is None else time.perf_counter() + max_wall_s
    done = start
    rd.cut_after(start * steps_per_chunk)  # a resumed run logs each step once
    terminal = Console().is_terminal
    columns = (TextColumn("{task.description}"), BarColumn(), TextColumn("{task.completed}/{task.total}"), TimeElapsedColumn(),
               TimeRemainingColumn(), TextColumn("{task.fields[summary]}"))  # fmt: skip
    with Progress(*columns, disable=not terminal) as progress:
        bar = progress.add_task(desc, total=n_chunks, completed=start, summary="")
        for c in range(start, n_chunks):
            state, metrics = chunk_fn(state, c)
            done = c + 1
            elapsed = time.perf_counter() - t0
            rd.log(done * steps_per_chunk, wall_s=elapsed, **metrics)
            summary = progress_summary(metrics)
            progress.update(bar, advance=1, summary=summary)
            if not terminal:  # a log file: one plain line per chunk, as it happens
                print(f"{desc}: {done}/{n_chunks} step {done * steps_per_chunk} {elapsed:.0f}s  {summary}", flush=True)
            bad = [k for k in finite_keys if not math.isfinite(float(metrics[k]))]
            if bad:
                raise DivergedError(
                    f"{desc}: {bad[0]} is {metrics[bad[0]]} at step {done * steps_per_chunk}; last good checkpoint: {ck.latest_step()}"
                )
            if after is not None:
                after(state, c)
            out_of_time = limit is not None and time.perf_counter() > limit
            finished = stop is not None and stop(state)
            if done % checkpoint_every == 0 or done == n_chunks or out_of_time or finished:
                ck.save(done * steps_per_chunk, state, config=config, wall_s=time.perf_counter() - t0, **(extra(state) if extra else {}))
            if out_of_time or finished:
                break
    return state, done
