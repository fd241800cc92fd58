"""The environments' configs and their validation: which body, its horizon, the task suite
(paper Table `tab:low_level_task_config`), the simplified agent's dynamics, and the names and
ids every stage shares.  ``envs`` owns them (it imports nothing from ``remap_jax``, whose
configs build on these), as each body keeps its defaults beside it.

:class:`ConfigError` and the small range checks are the ones every config of the project uses.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from dataclasses import dataclass, field, fields
from typing import Any, Literal, get_args

ALL_ENVS: tuple[str, ...] = ("simplified", "hopper", "walker2d", "halfcheetah", "ant")
BODIES: tuple[str, ...] = ALL_ENVS[1:]
TASK_NAMES: tuple[str, ...] = (
    "goal_forward",
    "goal_backward",
    "velocity_forward",
    "velocity_backward",
)
# the choices of the string fields (each once: the field's type and the tuple checked against)
Dynamics = Literal["mass_damper", "kinematic"]  # SimplifiedConfig.dynamics
AbstractState = Literal["com", "root"]  # EnvConfig.abstract_state
EnvReward = Literal["task", "relative", "relative_velocity", "forward"]  # EnvConfig.reward
DYNAMICS: tuple[str, ...] = get_args(Dynamics)
ABSTRACT_STATES: tuple[str, ...] = get_args(AbstractState)
ENV_REWARDS: tuple[str, ...] = get_args(EnvReward)


class ConfigError(ValueError):
    """A config value is outside what the program accepts."""

    def __init__(self, field_name: str, value: Any, allowed: str):
        self.field_name, self.value, self.allowed = field_name, value, allowed
        super().__init__(f"config field `{field_name}` = {value!r} is invalid: allowed {allowed}")


# --------------------------------------------------------------------------- configs


@dataclass(frozen=True)
class TaskConfig:
    """Target ranges of the four tasks (paper Table `tab:low_level_task_config`).

    Goal forward is ``(0, 10]`` and goal backward ``[-10, 0)``: the end at the start position
    is open, so a goal task never asks the agent to stay where it is.
    """

    goal_forward: tuple[float, float] = (0.0, 10.0)
    goal_backward: tuple[float, float] = (-10.0, 0.0)
    velocity_forward: tuple[float, float] = (1.0, 3.0)
    velocity_backward: tuple[float, float] = (-3.0, -1.0)
    # which tasks an episode samples from (names of TASK_NAMES); all four by default
    enabled: tuple[str, ...] = TASK_NAMES

    def ranges(self) -> tuple[tuple[float, float], ...]:
        """Ranges in task-id order."""
        return tuple(getattr(self, n) for n in TASK_NAMES)


@dataclass(frozen=True)
class SimplifiedConfig:
    """The 1-D simplified agent (paper eq. `toy_dynamic`; SPEC section 7 for the numbers).

    ``mass_damper``: ``m dv/dt = F - c v - m g`` with ``F = force_scale * a``, semi-implicit
    Euler, velocity clipped to ``+-v_max``.  ``kinematic``: ``x' = x + a_max * a``.
    """

    dynamics: Dynamics = "mass_damper"
    mass: float = 1.0
    damping: float = 10.0
    force_scale: float = 50.0
    gravity: float = 0.0
    dt: float = 0.1
    v_max: float = 5.0
    a_max: float = 0.5
    reset_noise_scale: float = 0.0
    # per-episode speed factor, log-uniform in [lo, hi] (dynamics randomization; (1, 1): off)
    speed_scale: tuple[float, float] = (1.0, 1.0)


@dataclass(frozen=True)
class EnvConfig:
    """One environment: which body, its horizon, the task suite and the abstract state.

    ``horizon`` is the default episode length in env steps; the episode wrapper keeps it in the
    env state, so a curriculum can change it without recompiling.
    """

    name: str = "simplified"
    horizon: int = 200
    abstract_state: AbstractState = "com"
    tasks: TaskConfig = field(default_factory=TaskConfig)
    # MJX bodies: brax's defaults where None
    reset_noise_scale: float | None = None
    terminate_when_unhealthy: bool = True
    # "task": -|target - Phi_u(s)|; "relative": the authors' -|target - Phi_u(s)| / |target|
    # (their simplified agent's reward, toy1d_multi._step), with |target| floored at
    # relative_floor so that a goal near the start stays finite; "relative_velocity": relative on
    # the velocity tasks, plain on the goals (a metre off a far goal costs what it costs on a
    # near one); "forward": the body's own brax
    # reward (forward velocity + healthy bonus - control cost), to check SAC on the standard
    # locomotion benchmark
    reward: EnvReward = "task"
    relative_floor: float = 1.0  # the authors' smallest goal is 1 m
    # MJX bodies: the root's x position in the observation (goal tracking needs it); brax's
    # locomotion envs leave it out, so the forward-reward benchmark against brax does too
    observe_x: bool = True
    simplified: SimplifiedConfig = field(default_factory=SimplifiedConfig)


DEFAULT_HORIZON = {"simplified": 200, "hopper": 1000, "walker2d": 1000, "halfcheetah": 1000, "ant": 1000}


def env_config(name: str, **overrides: Any) -> EnvConfig:
    """The default config of env ``name`` with ``overrides`` (nested dataclasses as objects)."""
    if name not in ALL_ENVS:
        raise ConfigError("env.name", name, f"one of {ALL_ENVS}")
    cfg = EnvConfig(name=name, horizon=DEFAULT_HORIZON[name])
    known = {f.name for f in fields(EnvConfig)}
    unknown = set(overrides) - known
    if unknown:
        raise ConfigError(f"env.{sorted(unknown)[0]}", overrides[sorted(unknown)[0]], f"a field of EnvConfig {sorted(known)}")
    return dataclasses.replace(cfg, **overrides)


# --------------------------------------------------------------------------- validation


def _positive(name: str, value: int | float) -> None:
    if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
        raise ConfigError(name, value, "a finite number > 0")


def _nonneg(name: str, value: int | float) -> None:
    if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
        raise ConfigError(name, value, "a finite number >= 0")


INT32_LIMIT = 2**31  # counts, sizes and horizons are int32 inside the jitted programs


def _positive_ints(prefix: str, cfg: Any, names: tuple[str, ...]) -> None:
    """Each field ``names`` of ``cfg`` must be an integer > 0 (and an int32)."""
    for n in names:
        v = getattr(cfg, n)
        if not isinstance(v, int) or v <= 0:
            raise ConfigError(f"{prefix}.{n}", v, "an integer > 0")
        if v >= INT32_LIMIT:
            raise ConfigError(f"{prefix}.{n}", v, f"an integer below 2**31 = {INT32_LIMIT:,} (an int32 in the jitted program)")


def _one_of(name: str, value: Any, allowed: tuple[Any, ...]) -> None:
    if value not in allowed:
        raise ConfigError(name, value, f"one of {allowed}")


def _increasing(name: str, value: tuple[int, ...]) -> None:
    if any(b <= a for a, b in itertools.pairwise(value)):
        raise ConfigError(name, value, "strictly increasing values")


def validate_tasks(cfg: TaskConfig, prefix: str = "env.tasks") -> None:
    for n in TASK_NAMES:
        lo, hi = getattr(cfg, n)
        if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
            raise ConfigError(f"{prefix}.{n}", (lo, hi), "a non-empty finite range (low < high)")
    if not cfg.enabled:
        raise ConfigError(f"{prefix}.enabled", cfg.enabled, f"a non-empty subset of {TASK_NAMES}")
    for n in cfg.enabled:
        _one_of(f"{prefix}.enabled", n, TASK_NAMES)
    g_f, g_b = cfg.goal_forward, cfg.goal_backward
    if g_f[0] < 0 or g_b[1] > 0:
        raise ConfigError(f"{prefix}.goal_forward/goal_backward", (g_f, g_b), "forward goals >= 0 and backward goals <= 0")


def validate_env(cfg: EnvConfig, prefix: str = "env") -> None:
    _one_of(f"{prefix}.name", cfg.name, ALL_ENVS)
    _positive_ints(prefix, cfg, ("horizon",))
    _one_of(f"{prefix}.abstract_state", cfg.abstract_state, ABSTRACT_STATES)
    validate_tasks(cfg.tasks, f"{prefix}.tasks")
    _one_of(f"{prefix}.reward", cfg.reward, ENV_REWARDS)
    _positive(f"{prefix}.relative_floor", cfg.relative_floor)
    if cfg.reward == "forward" and cfg.name == "simplified":
        raise ConfigError(f"{prefix}.reward", cfg.reward, "'task' for the simplified agent (it has no body reward)")
    if not cfg.observe_x and (cfg.reward != "forward" or cfg.name == "simplified"):
        raise ConfigError(f"{prefix}.observe_x", cfg.observe_x, "True unless an MJX body runs the 'forward' reward (task policies need x)")
    if cfg.reset_noise_scale is not None:
        _nonneg(f"{prefix}.reset_noise_scale", cfg.reset_noise_scale)
    s = cfg.simplified
    _one_of(f"{prefix}.simplified.dynamics", s.dynamics, DYNAMICS)
    for n in ("mass", "dt", "v_max", "a_max", "force_scale"):
        _positive(f"{prefix}.simplified.{n}", getattr(s, n))
    _nonneg(f"{prefix}.simplified.damping", s.damping)
    _nonneg(f"{prefix}.simplified.reset_noise_scale", s.reset_noise_scale)
    lo, hi = s.speed_scale
    if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo <= hi):
        raise ConfigError(f"{prefix}.simplified.speed_scale", s.speed_scale, "(lo, hi) with 0 < lo <= hi")
