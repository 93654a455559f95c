"""End-to-end runs of ``python -m sb3_mistransfer.train`` / ``enjoy`` on every zoo config (in subprocesses)."""

import configparser
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zoo_testing
from zoo_testing import CONFIG_DIR, ZooRun, run_all, run_folder

from sb3_mistransfer import MISGPOMDP, TrajectoryDataset

LQG, CARTPOLE, MINIGOLF = "mistransfer/LQG1D-v0", "mistransfer/ContinuousCartPole-v0", "mistransfer/Minigolf-v0"
DISCRETE = "mistransfer/DiscreteCartPole-v0"
MLP = ["policy:'MlpPolicy'", "policy_kwargs:dict(net_arch=[16, 16])"]
SMALL_SOURCES = ["sources.n_tasks:2", "sources.episodes_per_pair:2"]
CARTPOLE_GAINS = "sources.policy_params:[[0.05, 0.25, 1.5, 0.5], [0.1, 0.5, 3.0, 1.0]]"
LQG_EVAL = ["--eval-freq", "100", "--n-eval-envs", "2", "--eval-episodes", "2"]
#: name -> (algo, env, steps, extra flags); every run also gets --num-threads 1 and -f logs (RUN_FOLDERS: another)
TRAIN_RUNS: dict[str, tuple[str, str, int, list[str]]] = {
    # two batches of at most ess_min = 20 episodes of 20 steps: at least two updates whatever the sources' ESS
    "mis_gpomdp-lqg": ("mis_gpomdp", LQG, 800, ["--seed", "3", *LQG_EVAL, "-tb", "tb", "-params", *SMALL_SOURCES]),
    "mis_gpomdp-cartpole": (
        "mis_gpomdp",
        CARTPOLE,
        1200,
        ["--seed", "0", "--eval-freq", "-1", "-params", *SMALL_SOURCES, CARTPOLE_GAINS],
    ),
    "mis_gpomdp-minigolf": (
        "mis_gpomdp",
        MINIGOLF,
        800,  # two batches of at most ess_min = 20 episodes of at most 20 steps: at least two updates
        ["--seed", "0", "--eval-freq", "-1", "--progress", "-params", *SMALL_SOURCES],
    ),
    "gpomdp-lqg": (
        "gpomdp",
        LQG,
        400,
        ["--seed", "5", "--eval-freq", "-1", "-params", "batch_episodes:4", "learning_rate:2e-5"],
    ),
    "gpomdp-cartpole": ("gpomdp", CARTPOLE, 600, ["--seed", "0", "--eval-freq", "-1"]),
    "mis_gpomdp-discrete": (
        "mis_gpomdp",
        DISCRETE,
        1200,
        [
            "--seed",
            "0",
            "--eval-freq",
            "-1",
            "-params",
            *SMALL_SOURCES,
            "sources.policy_params:[[0, 0, 0, 0, 0.1, 0.5, 3.0, 1.0]]",
        ],
    ),
    # an MLP policy reusing its own batches (PD-MIS without sources) and the GPOMDP baseline with it
    "mis_gpomdp-mlp": ("mis_gpomdp", CARTPOLE, 1200, ["--seed", "0", "--eval-freq", "-1", "-params", *MLP, "sources:None"]),
    "gpomdp-discrete-mlp": ("gpomdp", DISCRETE, 600, ["--seed", "0", "--eval-freq", "-1", "-params", *MLP]),
    "gpomdp-minigolf": ("gpomdp", MINIGOLF, 300, ["--seed", "0", "--eval-freq", "-1"]),
}
EXPECTED_ESTIMATOR = {
    "mis_gpomdp-lqg": "PDCV",
    "mis_gpomdp-cartpole": "PD-MIS",
    "mis_gpomdp-minigolf": "PDCV",
    "mis_gpomdp-discrete": "PD-MIS",
    "mis_gpomdp-mlp": "PD-MIS",
}
#: runs whose env has another run in "logs" get their own folder (run ids would depend on the order of the runs)
RUN_FOLDERS = {"mis_gpomdp-mlp": "logs_mlp"}
#: runs with an MLP policy (the others: LinearPolicy)
MLP_RUNS = ("mis_gpomdp-mlp", "gpomdp-discrete-mlp")
#: source components of each transfer run (tasks x behaviours)
SOURCE_COMPONENTS = {
    "mis_gpomdp-lqg": 2 * 8,
    "mis_gpomdp-cartpole": 2 * 2,
    "mis_gpomdp-minigolf": 2 * 10,
    "mis_gpomdp-discrete": 2,
    "mis_gpomdp-mlp": 0,
}
#: name -> (-params overrides of the LQG mis_gpomdp config, text the error message must contain)
BROKEN_SOURCES: dict[str, tuple[list[str], str]] = {
    "unknown-key": (["sources.n_task:2"], "sources.n_task: unknown key (did you mean 'n_tasks'?)"),
    "missing-policy-params": (
        ["sources:dict(sampler=dict(A=[0.6, 1.4]), n_tasks=2, episodes_per_pair=2)"],
        "sources.policy_params: missing",
    ),
    "missing-path": (["sources:'no_such_dataset.npz'"], "sources: dataset file 'no_such_dataset.npz' does not exist"),
}


def _train_args(algo: str, env_id: str, steps: int, extra: list[str], folder: str = "logs") -> list[str]:
    return [
        "--algo",
        algo,
        "--env",
        env_id,
        "-conf",
        str(CONFIG_DIR / f"{algo}.yml"),
        "-n",
        str(steps),
        "-f",
        folder,
        "--num-threads",
        "1",
        *extra,
    ]


@pytest.fixture(scope="module")
def zoo(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """
    Every command of this module, run once: the trainings and the broken configs, then resume / repeat / enjoy.
    The headline commands run as ``python -m ...`` processes, the others batched in one process (see zoo_testing).
    """
    work = tmp_path_factory.mktemp("zoo")
    cache = work / "cache"
    trainings = {
        name: ("sb3_mistransfer.train", _train_args(*spec, folder=RUN_FOLDERS.get(name, "logs")))
        for name, spec in TRAIN_RUNS.items()
    }
    broken = {
        f"broken-{name}": (
            "sb3_mistransfer.train",
            _train_args("mis_gpomdp", LQG, 100, ["--eval-freq", "-1", "-params", *overrides], folder="logs_broken"),
        )
        for name, (overrides, _) in BROKEN_SOURCES.items()
    }
    broken["normalize"] = (
        "sb3_mistransfer.train",
        _train_args("gpomdp", LQG, 100, ["--eval-freq", "-1", "-params", "normalize:True"], folder="logs_normalize"),
    )
    # no -conf, and no zoo_configs/ in the working folder: the package's own config is used
    trainings["default-config"] = (
        "sb3_mistransfer.train",
        ["--algo", "gpomdp", "--env", LQG, "-n", "100", "-f", "logs_default", "--eval-freq", "-1", "--num-threads", "1"],
    )
    cli = {"mis_gpomdp-lqg": trainings.pop("mis_gpomdp-lqg"), "broken-unknown-key": broken.pop("broken-unknown-key")}
    runs = run_all(cli, {**trainings, **broken}, work, cache)
    first_lqg = run_folder(work / "logs", "mis_gpomdp", LQG) / "mistransfer-LQG1D-v0.zip"
    algo, env_id, steps, extra = TRAIN_RUNS["mis_gpomdp-lqg"]
    resume = ["--seed", "3", "--eval-freq", "-1", "-i", str(first_lqg), "-params", *SMALL_SOURCES]
    cli = {
        "resume": ("sb3_mistransfer.train", _train_args(algo, env_id, 200, resume)),
        "enjoy-mis_gpomdp": (
            "sb3_mistransfer.enjoy",
            ["--algo", "mis_gpomdp", "--env", LQG, "-f", "logs", "--exp-id", "1", "--load-best", "--no-render", "-n", "50"],
        ),
    }
    batched = {
        "repeat": (
            "sb3_mistransfer.train",
            _train_args(algo, env_id, steps, [e for e in extra if e not in ("-tb", "tb")], "logs_repeat"),
        ),
        "enjoy-gpomdp": (
            "sb3_mistransfer.enjoy",
            ["--algo", "gpomdp", "--env", MINIGOLF, "-f", "logs", "--no-render", "-n", "50"],
        ),
    }
    runs.update(run_all(cli, batched, work, cache))
    return {"work": work, "runs": runs}


def _run(zoo: dict[str, Any], name: str) -> ZooRun:
    return zoo["runs"][name].check()


def _model(zoo: dict[str, Any], name: str, run_id: int = 1, folder: str | None = None) -> tuple[MISGPOMDP, Path]:
    algo, env_id, _, _ = TRAIN_RUNS[name]
    folder = folder or RUN_FOLDERS.get(name, "logs")
    path = run_folder(zoo["work"] / folder, algo, env_id, run_id)
    return MISGPOMDP.load(path / f"{env_id.replace('/', '-')}.zip"), path


@pytest.mark.parametrize("name", sorted(TRAIN_RUNS))
def test_train_every_config(zoo: dict[str, Any], name: str) -> None:
    _run(zoo, name)
    algo, env_id, steps, _ = TRAIN_RUNS[name]
    model, path = _model(zoo, name)
    assert (path / env_id.replace("/", "-") / "config.yml").is_file()
    assert (path / "0.monitor.csv").is_file()
    assert model.num_timesteps >= steps
    assert model._n_updates >= 2
    assert model.estimator == EXPECTED_ESTIMATOR.get(name, "GPOMDP")
    assert type(model.policy).__name__ == ("MlpPolicy" if name in MLP_RUNS else "LinearPolicy")
    if name in MLP_RUNS:
        assert model.policy.net_arch == [16, 16]
    elif name != "gpomdp-minigolf":  # at theta_0 = 0 every minigolf episode scores -20: GPOMDP's gradient is 0 there
        theta0 = np.full_like(model.get_policy_params(), -0.1 if env_id == LQG else 0.0)
        assert not np.allclose(model.get_policy_params(), theta0)
    trajectories = path / "trajectories.npz"
    if algo == "mis_gpomdp":  # sources + every target batch, reusable as sources
        dataset = TrajectoryDataset.load(trajectories)
        origins = [c.origin for c in dataset.components]
        assert origins.count("target") == model._n_updates
        assert origins.count("source") == SOURCE_COMPONENTS[name]
    else:
        assert not trajectories.exists()


def test_params_and_string_policy_kwargs(zoo: dict[str, Any]) -> None:
    _run(zoo, "gpomdp-lqg")
    model, _ = _model(zoo, "gpomdp-lqg")
    assert model.batch_episodes == 4
    assert model.lr_schedule(1.0) == pytest.approx(2e-5)
    _run(zoo, "gpomdp-minigolf")  # policy_kwargs is a "dict(...)" string in gpomdp.yml
    model, _ = _model(zoo, "gpomdp-minigolf")
    assert model.policy_kwargs == {"features": "polynomial", "degree": 3, "scale": 20.0, "bias": True}
    assert model.get_policy_params().shape == (4,)
    assert model.optimizer == "adam"


def test_nested_sources_overrides(zoo: dict[str, Any]) -> None:
    _run(zoo, "mis_gpomdp-cartpole")
    _, path = _model(zoo, "mis_gpomdp-cartpole")
    sources = [c for c in TrajectoryDataset.load(path / "trajectories.npz").components if c.origin == "source"]
    assert {tuple(np.round(c.policy_params, 6)) for c in sources} == {(0.05, 0.25, 1.5, 0.5), (0.1, 0.5, 3.0, 1.0)}
    assert len({tuple(sorted(c.task.items())) for c in sources}) == 2
    for c in sources:
        assert 0.8 <= c.task["masscart"] <= 1.2 and 0.3 <= c.task["length"] <= 0.7
    config = (path / "mistransfer-ContinuousCartPole-v0" / "config.yml").read_text()
    assert "n_tasks: 2" in config and "episodes_per_pair: 2" in config  # the effective spec is recorded


def test_eval_callback_and_tensorboard(zoo: dict[str, Any]) -> None:
    from tensorboard.backend.event_processing import event_accumulator  # the test extra installs tensorboard

    _run(zoo, "mis_gpomdp-lqg")
    _, path = _model(zoo, "mis_gpomdp-lqg")
    evaluations = np.load(path / "evaluations.npz")
    assert evaluations["results"].shape[0] >= 2 and evaluations["results"].shape[1] == 2
    assert (path / "best_model.zip").is_file()
    events = sorted((zoo["work"] / "tb" / "mistransfer-LQG1D-v0").glob("MISGPOMDP_*/events.out.tfevents.*"))
    assert events, "no tensorboard event file"
    accumulator = event_accumulator.EventAccumulator(str(events[0].parent))
    accumulator.Reload()
    tags = set(accumulator.Tags()["scalars"])
    expected = {"train/ess", "train/batch_episodes", "train/grad_norm", "rollout/ep_rew_mean", "eval/mean_reward"}
    expected |= {f"train/weights_{stat}" for stat in ("mean", "max", "min", "var")}
    assert expected <= tags, sorted(expected - tags)
    batch_sizes = [event.value for event in accumulator.Scalars("train/batch_episodes")]
    assert len(batch_sizes) >= 2 and all(size >= 5 for size in batch_sizes)  # n_min = 5
    assert all(event.value > 0 for event in accumulator.Scalars("train/ess"))


def test_resume_reuses_model_and_trajectories(zoo: dict[str, Any]) -> None:
    resumed = _run(zoo, "resume")
    assert "Resuming with the" in resumed.stdout and "Loading pretrained agent" in resumed.stdout
    first, first_path = _model(zoo, "mis_gpomdp-lqg")
    _, second_path = _model(zoo, "mis_gpomdp-lqg", run_id=2)
    before = TrajectoryDataset.load(first_path / "trajectories.npz")
    after = TrajectoryDataset.load(second_path / "trajectories.npz")
    assert after.n_components > before.n_components
    assert [c.policy_params.tolist() for c in after.components[: before.n_components]] == [
        c.policy_params.tolist() for c in before.components
    ]
    # the first new batch was collected by the saved policy, not by the config's theta_init
    np.testing.assert_allclose(after.components[before.n_components].policy_params, first.get_policy_params())


def test_seed_reproducible_and_sources_cached(zoo: dict[str, Any]) -> None:
    repeat = _run(zoo, "repeat")
    assert "from cache" in repeat.stdout
    first, _ = _model(zoo, "mis_gpomdp-lqg")
    second, _ = _model(zoo, "mis_gpomdp-lqg", folder="logs_repeat")
    np.testing.assert_array_equal(first.get_policy_params(), second.get_policy_params())
    cached = list((zoo["work"] / "cache").glob("*.npz"))
    assert len(cached) == 4  # one per mis_gpomdp config with inline sources (lqg, cart-pole, minigolf, discrete)
    assert not list((zoo["work"] / "cache").glob(".*.tmp"))


@pytest.mark.parametrize("name", ["enjoy-mis_gpomdp", "enjoy-gpomdp"])
def test_enjoy(zoo: dict[str, Any], name: str) -> None:
    run = _run(zoo, name)
    assert "Episode Reward" in run.stdout and "Mean reward" in run.stdout


@pytest.mark.parametrize("name", sorted(BROKEN_SOURCES))
def test_broken_sources_fail_before_training(zoo: dict[str, Any], name: str) -> None:
    run = zoo["runs"][f"broken-{name}"]
    assert run.returncode == 2, run.stderr
    assert BROKEN_SOURCES[name][1] in run.stderr
    assert "Traceback" not in run.stderr
    assert not (zoo["work"] / "logs_broken").exists()  # nothing was created, let alone trained


def test_normalize_is_rejected_before_training(zoo: dict[str, Any]) -> None:
    run = zoo["runs"]["normalize"]
    assert run.returncode != 0
    assert "normalize: MISGPOMDP reuses stored raw trajectories" in run.stderr
    assert not (zoo["work"] / "logs_normalize").exists()


def test_the_default_config_is_the_packaged_one(zoo: dict[str, Any]) -> None:
    run = _run(zoo, "default-config")
    assert not (zoo["work"] / "zoo_configs").exists()
    assert f"Using the default config {CONFIG_DIR / 'gpomdp.yml'}" in run.stdout
    model = MISGPOMDP.load(run_folder(zoo["work"] / "logs_default", "gpomdp", LQG) / "mistransfer-LQG1D-v0.zip")
    assert model.batch_episodes == 10 and model.lr_schedule(1.0) == pytest.approx(1e-5)  # gpomdp.yml's LQG entry


#: runs the zoo's train with tensorboard unavailable (as with the zoo extra before it listed tensorboard)
_WITHOUT_TENSORBOARD = """
import sys
sys.modules["tensorboard"] = sys.modules["torch.utils.tensorboard"] = None  # import fails as if not installed
from sb3_mistransfer import train
train.main(sys.argv[1:])
"""


def test_progress_bar_shows_the_real_import_error(tmp_path: Path) -> None:
    args = _train_args("gpomdp", LQG, 100, ["--eval-freq", "-1", "--progress", "-tb", "tb"])
    done = subprocess.run(
        [sys.executable, "-c", _WITHOUT_TENSORBOARD, *args],
        cwd=tmp_path,
        env=zoo_testing.child_environment(tmp_path / "cache"),
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert done.returncode != 0
    assert "ImportError: Trying to log data to tensorboard but tensorboard is not installed" in done.stderr, done.stderr
    assert "pbar" not in done.stderr


def test_the_zoo_extra_has_tensorboard() -> None:
    config = configparser.ConfigParser()
    config.read(CONFIG_DIR.parent / "setup.cfg")
    extra = {line.strip() for line in config["options.extras_require"]["zoo"].splitlines() if line.strip()}
    assert {"tensorboard", "pyyaml", "requests"} <= extra and any(line.startswith("rl_zoo3") for line in extra)


def test_the_zoo_and_test_extras_have_pandas() -> None:
    # rl_zoo3 writes the report of a finished -optimize study with pandas (test_zoo_optimize runs one)
    config = configparser.ConfigParser()
    config.read(CONFIG_DIR.parent / "setup.cfg")
    for name in ("zoo", "test"):
        lines = config["options.extras_require"][name].splitlines()
        assert "pandas" in {line.strip() for line in lines}, name


def test_core_does_not_import_rl_zoo3() -> None:
    code = (
        "import sys, sb3_mistransfer, sb3_mistransfer.zoo, sb3_mistransfer.zoo.sources, sb3_mistransfer.train, "
        "sb3_mistransfer.enjoy, sb3_mistransfer.zoo.search_space; sys.exit('rl_zoo3' in sys.modules)"
    )
    environment = zoo_testing.child_environment(Path("unused"))
    assert subprocess.run([sys.executable, "-c", code], env=environment, check=False, timeout=120).returncode == 0


def test_nothing_leaked_into_the_test_process() -> None:
    import gymnasium

    assert "sb3_mistransfer.zoo.manager" not in sys.modules
    assert gymnasium.wrappers.TimeLimit.__name__ == "TimeLimit", "rl_zoo3's TimeLimit patch leaked into pytest"
