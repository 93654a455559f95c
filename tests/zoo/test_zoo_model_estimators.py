"""rl-zoo runs with estimated models: ``model_estimator``, ``model_estimator_kwargs`` and ``source_model_kwargs``."""

import textwrap
from pathlib import Path

import gymnasium as gym
from zoo_testing import run_folder, run_in_one_process

from sb3_mistransfer import MISGPOMDP
from sb3_mistransfer.models import DiscreteModelEstimator, GPTransitionModel

LQG = "mistransfer/LQG1D-v0"
CONFIG = textwrap.dedent(
    """
    mistransfer/LQG1D-v0:
      n_timesteps: 300
      policy: LinearPolicy
      policy_kwargs: {theta_init: [-0.1]}
      estimator: PD-MIS
      model_estimator: discrete
      model_estimator_kwargs:
        candidates: [{A: 1.0, B: 1.0}, {A: 1.2, B: 0.8}, {A: 0.8, B: 1.2}]
        n_sim: 5
      learning_rate: !!float 1e-5
      n_min: 3
      ess_min: 6
      sources:
        tasks: [{A: 0.9, B: 1.1}]
        policy_params: [[-0.2], [-0.4]]
        episodes_per_pair: 3
    """
)


def test_zoo_configs_choose_and_configure_the_model_estimator(tmp_path: Path) -> None:
    (tmp_path / "estimated.yml").write_text(CONFIG)
    common = ["--env", LQG, "-conf", str(tmp_path / "estimated.yml"), "--eval-freq", "-1", "--seed", "0", "--num-threads", "1"]
    jobs = {
        "yaml": ("sb3_mistransfer.train", ["--algo", "mis_gpomdp", *common, "-f", "logs_yaml"]),
        "params": (
            "sb3_mistransfer.train",
            [
                "--algo",
                "mis_gpomdp",
                *common,
                "-f",
                "logs_params",
                "-params",
                "model_estimator:'gp'",
                "model_estimator_kwargs:dict(rho=3.0, lengthscales=[5.0, 5.0], max_gp_samples=100)",
                "source_models:'estimated'",
                'source_model_kwargs:"dict(max_gp_samples=50)"',  # a string, as a YAML file could hold it
            ],
        ),
    }
    runs = run_in_one_process(jobs, tmp_path, tmp_path / "cache")
    for name in jobs:
        runs[name].check()

    yaml_run = run_folder(tmp_path / "logs_yaml", "mis_gpomdp", LQG)
    model = MISGPOMDP.load(yaml_run / "mistransfer-LQG1D-v0.zip", env=gym.make(LQG), sources=yaml_run / "trajectories.npz")
    assert model.model_estimator == "discrete" and model.model_estimator_kwargs["n_sim"] == 5
    assert isinstance(model.target_model_estimator, DiscreteModelEstimator)
    # loaded: the posterior is rebuilt from the saved target batches
    assert model.target_model_estimator.chosen == 0 and model.target_model_estimator.posterior[0] > 0.99

    params_run = run_folder(tmp_path / "logs_params", "mis_gpomdp", LQG)
    model = MISGPOMDP.load(params_run / "mistransfer-LQG1D-v0.zip", env=gym.make(LQG), sources=params_run / "trajectories.npz")
    assert model.model_estimator == "gp" and model.source_models == "estimated"
    assert model.source_model_kwargs == {"max_gp_samples": 50}
    source_model = model.trajectory_buffer.tasks[1].model
    assert isinstance(source_model, GPTransitionModel) and source_model.n_samples == 50
