"""Run directories: ``config.json``, ``metrics.jsonl``, TensorBoard events (SPEC section 3).

``config.json`` records the config, the git commit, the package versions and the device.
A run directory that already holds a run is never overwritten: start a new ``--out`` or pass
``--resume``.
"""

from __future__ import annotations

import json
import os
import platform
import subprocess
import time
from collections.abc import Callable
from importlib import metadata
from pathlib import Path
from typing import Any

import jax
import numpy as np

from remap_jax.errors import RunDirError
from remap_jax.report import json_ready, write_json

PACKAGES = ("jax", "jaxlib", "brax", "mujoco", "mujoco-mjx", "flax", "optax", "distrax", "orbax-checkpoint", "numpy", "scikit-learn")


def git_commit() -> str | None:
    try:
        root = Path(__file__).resolve().parent.parent
        out = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5)
        return out.stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        return None


def package_versions() -> dict[str, str | None]:
    out: dict[str, str | None] = {}
    for p in PACKAGES:
        try:
            out[p] = metadata.version(p)
        except metadata.PackageNotFoundError:
            out[p] = None
    return out


def device_info() -> dict[str, Any]:
    d = jax.devices()[0]
    return {
        "platform": d.platform,
        "device_kind": d.device_kind,
        "device_count": jax.device_count(),
        "host": platform.node(),
        "processor": platform.processor() or platform.machine(),
    }


def device_name() -> str:
    """A short name of the device that produced a number (e.g. 'NVIDIA H100 80GB HBM3', 'cpu x2')."""
    d = jax.devices()[0]
    if d.platform == "cpu":
        return f"cpu ({os.cpu_count()} cores)"
    return d.device_kind


def time_calls(call: Callable[[Any, int], Any], state: Any, repeats: int) -> tuple[Any, float, list[float]]:
    """Wall seconds of ``call(state, i)``, each call's result the next one's ``state``: call 0
    compiles (its seconds returned apart), calls ``1..repeats`` are timed, each blocked until
    its result is ready.  Returns ``(last state, first call's seconds, the repeats' seconds)``
    (the benchmark scripts' one timing loop)."""
    t0 = time.perf_counter()
    state = jax.block_until_ready(call(state, 0))
    first_s = time.perf_counter() - t0
    times = []
    for i in range(1, repeats + 1):
        t0 = time.perf_counter()
        state = jax.block_until_ready(call(state, i))
        times.append(time.perf_counter() - t0)
    return state, first_s, times


class RunDir:
    """One run's output folder."""

    def __init__(self, out: str | Path, config: Any, resume: bool = False, tensorboard: bool = True, metrics: bool = True):
        from remap_jax.config import to_dict

        self.path = Path(out)
        cfg_file = self.path / "config.json"
        if cfg_file.exists() and not resume:
            raise RunDirError(f"{self.path} already holds a run (config.json); pass --resume to continue it or choose another --out")
        if resume and not cfg_file.exists():
            raise RunDirError(f"--resume: {self.path} holds no run (no config.json); check the path, or leave out --resume to start one")
        self.path.mkdir(parents=True, exist_ok=True)
        self.config = to_dict(config)
        if resume and cfg_file.exists():
            saved = json.loads(cfg_file.read_text()).get("config")
            if saved is not None and saved != json_ready(self.config):
                from remap_jax.checkpoint import config_diff, diff_text

                text = diff_text(config_diff(saved, json_ready(self.config)))
                raise RunDirError(f"--resume with a config that differs from {cfg_file} ({text}); use the same preset and overrides")
        else:
            write_json(
                cfg_file,
                {
                    "config": self.config,
                    "git_commit": git_commit(),
                    "packages": package_versions(),
                    "device": device_info(),
                    "created": time.time(),
                },
            )
        # a run that logs no steps (a deployment) keeps only its config.json
        self._metrics = open(self.path / "metrics.jsonl", "a") if metrics else None  # noqa: SIM115 (kept open for the run)
        self._tb = None
        if tensorboard:
            from tensorboardX import SummaryWriter

            self._tb = SummaryWriter(str(self.path / "tb"))

    def log(self, step: int, **metrics: Any) -> None:
        """Append one JSON line and TensorBoard scalars for the numeric entries."""
        row = {"step": int(step), **json_ready(metrics)}
        self._metrics.write(json.dumps(row) + "\n")
        self._metrics.flush()
        if self._tb is not None:
            for k, v in row.items():
                if k != "step" and isinstance(v, (int, float)) and np.isfinite(v):
                    self._tb.add_scalar(k, v, int(step))
            self._tb.flush()

    def cut_after(self, step: int) -> int:
        """Drop the rows after ``step`` (those a killed run logged after its last checkpoint, which
        its resume logs again): ``metrics.jsonl`` is rewritten without them and TensorBoard hides
        them (``purge_step``).  Returns how many rows were dropped."""
        path = self.path / "metrics.jsonl"
        self._metrics.close()
        lines = [line for line in path.read_text().splitlines() if line.strip()]
        kept = [line for line in lines if json.loads(line).get("step", 0) <= step]
        if len(kept) < len(lines):
            path.write_text("".join(line + "\n" for line in kept))
            if self._tb is not None:
                from tensorboardX import SummaryWriter

                self._tb.close()
                self._tb = SummaryWriter(str(self.path / "tb"), purge_step=int(step) + 1)
        self._metrics = open(path, "a")  # noqa: SIM115 (kept open for the run)
        return len(lines) - len(kept)

    def close(self) -> None:
        if self._metrics is not None:
            self._metrics.close()
        if self._tb is not None:
            self._tb.close()

    def __enter__(self) -> RunDir:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
