"""experiments/compare.py: eval.json rows side by side beside the paper's rows."""

from __future__ import annotations

import json

import numpy as np
import pytest

from remap_jax.config import TASK_NAMES, ConfigError
from remap_jax.runs.runlog import RunDirError


def _eval(agent: str, scale: float, protocol: str = "paper_text") -> dict:
    curves = {n: [scale * (i + 1) * (5 - t) for t in range(5)] for i, n in enumerate(TASK_NAMES)}
    return {"agent": agent, "protocol": protocol, "target_source": "task", "seeds": 2, "episodes_per_task": 3,
            "goal_mse_mean": 1.0 * scale, "goal_mse_final": 0.5 * scale, "vel_mse_mean": 0.25, "vel_mse_first10": 0.3, "vel_mse_final": 0.2,
            "task_accuracy": 0.9, "fall_rate": 0.0, "env_steps": {"meta": 100, "low_level": 20, "deploy_adaptation": 3},
            "per_task": {n: {"mse_per_step": c} for n, c in curves.items()}}  # fmt: skip


def test_compare_tables_each_body_beside_the_papers_rows_and_pools_the_curves(tmp_path):
    import compare

    from remap_jax.runs import compare as compare_run

    a = tmp_path / "a.json"
    a.write_text(json.dumps(_eval("halfcheetah", 2.0, "authors")))
    (tmp_path / "runs" / "hopper" / "task").mkdir(parents=True)
    (tmp_path / "runs" / "hopper" / "task" / "eval.json").write_text(json.dumps(_eval("hopper", 1.0)))
    out = tmp_path / "cmp"
    rec = compare.main(["--out", str(out), "--eval", f"cheetah authors={a}", "--from-dir", str(tmp_path / "runs")])
    assert sorted(rec["bodies"]) == ["halfcheetah", "hopper"]
    (hc,) = rec["bodies"]["halfcheetah"]
    assert hc[""] == "cheetah authors" and hc["protocol"] == "authors" and hc["env_steps"] == 123 and hc["seeds x episodes"] == "2 x 3"
    assert rec["bodies"]["hopper"][0][""] == "hopper/task" and rec["bodies"]["hopper"][0]["goal_mse_mean"] == 1.0
    md = (out / "compare.md").read_text()
    assert "| paper: PEARL (HalfCheetah) | pearl | 52.2 | 74.9 | 4.55 | 4.07 | 3.73 |" in md and "| 241,000,000 |" in md
    assert "| paper: ReMAP (HalfCheetah) | remap | 2.16 | 0.005 | 0.34 | 1.58 | 0.157 |" in md and "## hopper" in md
    assert "| cheetah authors | remap | 2 |" in md
    for f in ("mse_per_step.png", "mse_per_step_halfcheetah.png", "mse_per_step_hopper.png"):
        assert (out / f).stat().st_size > 0
    # one time axis: a baseline's records record_every env steps apart, ReMAP's a mean stride
    np.testing.assert_allclose(compare_run.record_seconds({"record_every": 8, "horizon": 3}, 0.05), [0.4, 0.8, 1.2])
    np.testing.assert_allclose(compare_run.record_seconds({"mean_stride": 8.5, "horizon": 2}, 0.008), [0.068, 0.136])
    assert compare_run.record_seconds({"horizon": 2}, 0.05) is None
    # the goal curve pools goal forward (1 x) and backward (2 x): 1.5 x (5 - t) x scale
    np.testing.assert_allclose(compare_run.pooled_curve(_eval("ant", 2.0), compare_run.GOAL_TASKS), [3.0 * (5 - t) for t in range(5)])
    np.testing.assert_allclose(compare_run.pooled_curve(_eval("ant", 2.0), compare_run.VELOCITY_TASKS), [7.0 * (5 - t) for t in range(5)])
    with pytest.raises(RunDirError, match="already holds a comparison"):
        compare.main(["--out", str(out), "--eval", f"x={a}"])
    for bad, match in ((["--eval", "no_path"], "NAME=PATH"), (["--eval", f"x={tmp_path / 'none.json'}"], "an eval.json"),
                       (["--from-dir", str(tmp_path / "cmp")], "eval.json files below"), ([], "at least one row")):  # fmt: skip
        with pytest.raises(ConfigError, match=match):
            compare.main(["--out", str(tmp_path / "bad"), *bad])
    (tmp_path / "partial.json").write_text(json.dumps({"agent": "ant"}))
    with pytest.raises(ConfigError, match="it lacks"):
        compare.main(["--out", str(tmp_path / "bad"), "--eval", f"x={tmp_path / 'partial.json'}"])
    assert not (tmp_path / "bad").exists()
