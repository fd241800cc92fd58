"""The names every stage's config shares: the presets, the paper's env steps per stage, and what
``--continue-from`` may change."""

from __future__ import annotations

# env steps the paper spent per stage (its tables; the low-level ones are to convergence)
PAPER_ENV_STEPS: dict[str, float] = {"meta": 16.0e6, "halfcheetah": 5.99e6, "ant": 3.30e6, "walker2d": 6.87e6, "hopper": 5.52e6,
                                     "deploy_adaptation": 0.40e6}  # fmt: skip
PRESETS: tuple[str, ...] = ("smoke", "cpu", "paper", "fast")
# what each preset is for, a line each (``--help`` lists them)
PRESET_DOCS: dict[str, str] = {
    "smoke": "tiny networks, batches and horizons: every stage in seconds, for tests",
    "cpu": "sized for a 2-core CPU: each stage in minutes, numbers that show the trend, not the paper's",
    "paper": "the paper's scale and the authors' update-to-data ratio (one update of batch 256 per env step)",
    "fast": "the GPU recipe for controllers (1024 envs, batch 4096, 16 updates per step, LayerNorm critics); meta and deploy as paper",
}
# what ``--continue-from`` (a training program going on from a saved module) may change: how
# long and how the module goes on training, never what it is (body, observation, networks,
# the reward's form, curriculum); the run records the changes in ``continued_from.json``.  The
# weights of the reward's extra terms may change, so that a controller can go on under a
# reshaped reward (its critics then relearn the scale)
CONTINUE_MAY_DIFFER: tuple[str, ...] = (
    "epochs",
    "max_env_steps",
    "chunk_steps",
    "checkpoint_every",
    "eval_rounds",
    "sac.num_envs",
    "sac.batch_size",
    "sac.replay_size",
    "sac.prefill_steps",
    "sac.prefill_policy",
    "sac.grad_updates_per_step",
    "sac.update_unroll",
    "sac.policy_delay",
    "sac.obs_clip",
    "parallel.data_shards",
    "parallel.placement",
    "healthy_bonus",
    "goal_near_bonus",
    "velocity_near_bonus",
    "goal_progress",
    "goal_progress_cap",
    "action_cost",
)
