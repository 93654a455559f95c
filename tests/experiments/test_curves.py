"""Learning curves of the runs: the current policy on fresh episodes at fixed points, budgets in target episodes."""

from dataclasses import replace

import numpy as np

from sb3_mistransfer.experiments.runs import RunJob, learner_rows, result_config, variant_config
from sb3_mistransfer.experiments.scenarios import MINIGOLF_STEP_SIZES_SCENARIO, SCENARIOS, Variant

#: a minigolf GPOMDP learner that hardly moves from an initial policy that putts far too hard: most episodes end
#: after one or two strokes (-100 when the ball leaves the green), so a budget of env steps would hold ~10x more
#: episodes than the budget of target episodes
OVERSHOOT = Variant(
    key="overshoot",
    label="overshoot",
    estimator="GPOMDP",
    params={
        "batch_episodes": 5,
        "learning_rate": 1e-9,
        "optimizer": "sgd",
        "policy_kwargs": {**MINIGOLF_STEP_SIZES_SCENARIO.learner_defaults["policy_kwargs"], "theta_init": [20.0, 0, 0, 0]},
    },
)
SCENARIO = replace(MINIGOLF_STEP_SIZES_SCENARIO, variants=(OVERSHOOT,), evaluation_episodes=3, evaluation_every=20)


def test_short_episodes_stop_at_the_budget_of_target_episodes_and_the_curve_is_on_fresh_episodes() -> None:
    rows, status, _, _ = learner_rows(RunJob(SCENARIO.name, OVERSHOOT.key, 0, 42), SCENARIO, OVERSHOOT)
    assert status == "ok"
    batches = np.array([r["batch_episodes"] for r in rows[:-1]])
    assert np.mean([r["batch_return"] for r in rows[:-1]]) < -60  # the premise: overshooting putts
    # the batch that crosses the budget is completed, no other one is started
    assert batches.sum() == 45 and rows[-1]["target_episodes"] == 45
    # one evaluation per point 0, 20, 40 (the budget 42 falls in the batch of the point 40, same policy)
    points = [r["eval_at"] for r in rows if np.isfinite(r["eval_at"])]
    assert points == [0.0, 20.0, 40.0]
    assert [r["target_episodes"] for r in rows if np.isfinite(r["eval_at"])] == points
    # the final policy is evaluated on its own for the final-policy tables
    assert np.isnan(rows[-1]["eval_at"]) and np.isfinite(rows[-1]["eval_return"])
    # deterministic: the same job gives the same evaluations
    again, _, _, _ = learner_rows(RunJob(SCENARIO.name, OVERSHOOT.key, 0, 42), SCENARIO, OVERSHOOT)
    assert [r["eval_return"] for r in again if np.isfinite(r["eval_at"])] == [
        r["eval_return"] for r in rows if np.isfinite(r["eval_at"])
    ]


def test_only_scenarios_with_fresh_episode_curves_add_them_to_the_run_identity() -> None:
    # folders of the LQR scenarios written before the curves existed keep matching (they resume, not rerun)
    lqr = SCENARIOS["lqr-transfer"]
    assert "evaluation_every" not in result_config(variant_config(lqr, lqr.variants[0]))
    minigolf = SCENARIOS["minigolf-step-sizes"]
    assert result_config(variant_config(minigolf, minigolf.variants[0]))["evaluation_every"] == 50
