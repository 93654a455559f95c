"""
Plug MISGPOMDP into rl-baselines3-zoo (``rl_zoo3`` 2.9).

``rl_zoo3`` has no plugin mechanism: its ``train()`` and ``enjoy()`` build ``--algo ... choices=list(ALGOS)`` when
they parse the command line, so the algorithms must be in ``rl_zoo3.utils.ALGOS`` before that (``--gym-packages`` is
imported too late). :func:`register` adds

- ``mis_gpomdp``: :class:`~sb3_mistransfer.MISGPOMDP` (estimator from the config, default PDCV);
- ``gpomdp``: the same class with ``estimator: GPOMDP`` by default (no transfer; ``REINFORCE`` is also accepted),

to that dict (every rl_zoo3 module shares the one object), adds hyperparameter samplers for ``-optimize`` (whose
search space is :mod:`sb3_mistransfer.zoo.search_space`), and
replaces the experiment manager used by ``rl_zoo3.train`` with :class:`MisTransferExperimentManager`, which

- turns the ``sources`` hyperparameter (a path, an inline spec, or a list) into a dataset before the model is
  built, validating it before anything else happens (see :mod:`sb3_mistransfer.zoo.sources`); nested keys can be
  overridden on the command line with ``-params sources.n_tasks:2``;
- saves the trajectories next to the trained model (``trajectories.npz``) and, when training resumes with
  ``-i .../model.zip``, reuses that file (the sources and every past target batch) as the sources;
- runs on the CPU when ``--device auto`` (the default): the policy is a small linear map.

Importing this module imports ``rl_zoo3``, which patches gymnasium's ``TimeLimit`` process-wide.
"""

import argparse
import copy
import os
import sys
import types
from collections import OrderedDict
from collections.abc import Sequence
from pathlib import Path
from typing import Any, cast

# isort: off
import rl_zoo3  # (first: applies rl_zoo3's gym patches, as rl_zoo3's own scripts do)
import rl_zoo3.exp_manager
import rl_zoo3.hyperparams_opt
import rl_zoo3.train
import rl_zoo3.utils

# isort: on
from rl_zoo3.exp_manager import ExperimentManager
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import CheckpointCallback, ProgressBarCallback

import envs  # noqa: F401  (registers the mistransfer/* ids)
from sb3_mistransfer.dataset import TrajectoryDataset
from sb3_mistransfer.estimators import NO_TRANSFER_ESTIMATORS
from sb3_mistransfer.estimators.table import estimator_spec
from sb3_mistransfer.mis_gpomdp import MISGPOMDP
from sb3_mistransfer.mis_gpomdp.mis_gpomdp import normalize_estimator
from sb3_mistransfer.zoo.saved_data import DATASET_FILE, saved_trajectories_path
from sb3_mistransfer.zoo.search_space import DEFAULT_ESTIMATORS, Sampler, describe_dimension, make_sampler, search_ranges
from sb3_mistransfer.zoo.sources import SourcesSpecError, load_sources, parse_kwargs_string, parse_sources

#: rl_zoo3 algorithm names registered by :func:`register`
ALGO_NAMES = ("mis_gpomdp", "gpomdp")
#: file name of the trajectories saved next to a trained model
#: prefix of command-line overrides of nested ``sources`` keys (``-params sources.n_tasks:2``)
SOURCES_OVERRIDE_PREFIX = "sources."
#: keyword-argument hyperparameters of the model estimators (mappings, or ``"dict(...)"`` strings)
MODEL_KWARGS_KEYS = ("model_estimator_kwargs", "source_model_kwargs")
#: the rl-zoo configs ``mis_gpomdp.yml`` and ``gpomdp.yml``: shipped in the package (``sb3_mistransfer/zoo_configs``)
#: by a regular install, the top-level ``zoo_configs/`` of the source checkout for an editable or source install
PACKAGED_CONFIG_DIR = Path(__file__).resolve().parents[1] / "zoo_configs"
CHECKOUT_CONFIG_DIR = Path(__file__).resolve().parents[2] / "zoo_configs"


def default_config(algo: str) -> Path | None:
    """
    :param algo: ``mis_gpomdp`` or ``gpomdp``
    :return: the config ``python -m sb3_mistransfer.train`` uses without ``-conf`` (None if there is none)
    """
    for folder in (PACKAGED_CONFIG_DIR, CHECKOUT_CONFIG_DIR):
        candidate = folder / f"{algo}.yml"
        if candidate.is_file():
            return candidate
    return None


def _samplers() -> dict[str, Sampler]:
    """rl_zoo3's ``-optimize`` samplers, by algorithm name (typed: mypy infers one rl_zoo3 sampler's type)."""
    return cast(dict[str, Sampler], rl_zoo3.hyperparams_opt.HYPERPARAMS_SAMPLER)


def _identity_converter(sampled_params: dict[str, Any]) -> dict[str, Any]:
    return dict(sampled_params)


def _set_nested(target: dict[str, Any] | list[Any], path: Sequence[str], value: Any, full_key: str) -> None:
    node: Any = target
    for depth, part in enumerate(path[:-1]):
        if isinstance(node, list):
            if not part.isdigit() or int(part) >= len(node):
                raise SourcesSpecError(f"{full_key}: {'.'.join(path[: depth + 1])!r} is not an index of the sources list")
            node = node[int(part)]
        else:
            node = node.setdefault(part, {})
        if not isinstance(node, (dict, list)):
            raise SourcesSpecError(f"{full_key}: cannot set a key inside {'.'.join(path[: depth + 1])!r} ({node!r})")
    last = path[-1]
    if isinstance(node, list):
        if not last.isdigit() or int(last) >= len(node):
            raise SourcesSpecError(f"{full_key}: {last!r} is not an index of the sources list")
        node[int(last)] = value
    else:
        node[last] = value


class _ProgressBar(ProgressBarCallback):
    """
    SB3's progress bar, safe to close when training never started: rl_zoo3 closes its first callback in a
    ``finally`` block, which would otherwise replace the error that stopped training (say, a missing tensorboard)
    with ``'ProgressBarCallback' object has no attribute 'pbar'``.
    """

    def _on_training_end(self) -> None:
        if hasattr(self, "pbar"):
            super()._on_training_end()


class MisTransferExperimentManager(ExperimentManager):
    """
    ``rl_zoo3``'s experiment manager plus the handling of MISGPOMDP's hyperparameters (only for the algorithms in
    :data:`ALGO_NAMES`; any other algorithm goes through unchanged).
    """

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._mistransfer = self.algo in ALGO_NAMES
        if self._mistransfer and str(self.device) == "auto":
            self.device = "cpu"

    # -- hyperparameters ----------------------------------------------------------------------------------------

    def read_hyperparameters(self) -> tuple[dict[str, Any], dict[str, Any]]:
        if not self._mistransfer:
            return super().read_hyperparameters()
        overrides: dict[str, Any] = {}
        if self.custom_hyperparams:
            overrides = {k: v for k, v in self.custom_hyperparams.items() if k.startswith(SOURCES_OVERRIDE_PREFIX)}
            self.custom_hyperparams = {k: v for k, v in self.custom_hyperparams.items() if k not in overrides}
        hyperparams, saved_hyperparams = super().read_hyperparameters()
        if not overrides:
            return hyperparams, saved_hyperparams
        sources = copy.deepcopy(hyperparams.get("sources"))
        if sources is None:
            sources = {}
        if not isinstance(sources, (dict, list)):
            first = next(iter(overrides))
            raise SourcesSpecError(f"{first}: 'sources' is {sources!r}, not an inline spec whose keys can be overridden")
        for key, value in overrides.items():
            path = key[len(SOURCES_OVERRIDE_PREFIX) :].split(".")
            if not all(path):
                raise SourcesSpecError(f"{key}: malformed override (expected sources.<key>[.<key>...]:<value>)")
            _set_nested(sources, path, value, key)
            print(f"Overriding {key}={value!r}")
        hyperparams["sources"] = sources
        return hyperparams, OrderedDict([(key, hyperparams[key]) for key in sorted(hyperparams)])

    def _preprocess_hyperparams(self, hyperparams: dict[str, Any]) -> tuple[dict[str, Any], Any, list, Any]:
        result = super()._preprocess_hyperparams(hyperparams)
        if self._mistransfer:
            self._prepare_mistransfer_kwargs(result[0])
        return result

    def _prepare_mistransfer_kwargs(self, hyperparams: dict[str, Any]) -> None:
        """Check the algorithm-specific keys and replace ``sources`` by a dataset (or ``None``)."""
        hyperparams.setdefault("policy", "LinearPolicy")
        if self.normalize:
            raise ValueError("normalize: MISGPOMDP reuses stored raw trajectories, which VecNormalize would invalidate")
        policy_kwargs = hyperparams.get("policy_kwargs")
        if policy_kwargs is not None and not isinstance(policy_kwargs, dict):
            raise ValueError(f"policy_kwargs: expected a mapping or a 'dict(...)' string, got {policy_kwargs!r}")
        for key in MODEL_KWARGS_KEYS:  # a mapping in the YAML, or a "dict(...)" string (e.g. from -params)
            value = hyperparams.get(key)
            if isinstance(value, str):
                hyperparams[key] = parse_kwargs_string(value, key)
            elif value is not None and not isinstance(value, dict):
                raise ValueError(f"{key}: expected a mapping or a 'dict(...)' string, got {value!r}")
        raw_sources = hyperparams.pop("sources", None)
        estimator = normalize_estimator(hyperparams.get("estimator", DEFAULT_ESTIMATORS[self.algo]))
        if self.algo == "gpomdp":
            if estimator_spec(estimator).transfer:
                raise ValueError(
                    f"estimator: --algo gpomdp runs {' or '.join(NO_TRANSFER_ESTIMATORS)} (no transfer), got "
                    f"{hyperparams['estimator']!r}; use --algo mis_gpomdp for transfer estimators"
                )
            if raw_sources is not None:
                raise SourcesSpecError(
                    "sources: --algo gpomdp learns from its last batch only and would ignore source data; "
                    "remove the entry or use --algo mis_gpomdp"
                )
        hyperparams["estimator"] = estimator
        env_id = self.env_name.gym_id
        resume = self._saved_trajectories() if estimator_spec(estimator).transfer else None
        if resume is not None:
            parse_sources(raw_sources, env_id, run_seed=self.seed, policy_kwargs=policy_kwargs)  # still validated
            print(f"Resuming with the {resume.n_trajectories} trajectories saved next to {self.trained_agent} as sources")
            hyperparams["sources"] = resume
            return
        hyperparams["sources"] = load_sources(
            raw_sources, env_id, run_seed=self.seed, policy_kwargs=policy_kwargs, verbose=self.verbose
        )

    def _saved_trajectories(self) -> TrajectoryDataset | None:
        if not self.continue_training:
            return None
        path = saved_trajectories_path(Path(self.trained_agent))
        return None if path is None else TrajectoryDataset.load(path)

    def create_callbacks(self) -> None:
        super().create_callbacks()
        self.callbacks = [_ProgressBar() if type(callback) is ProgressBarCallback else callback for callback in self.callbacks]
        if self._mistransfer:
            # --save-freq checkpoints keep the trajectories too (save_replay_buffer), so that -i CHECKPOINT resumes
            # with its data rather than from the config's sources.
            for callback in self.callbacks:
                if isinstance(callback, CheckpointCallback):
                    callback.save_replay_buffer = True

    # -- hyperparameter search ----------------------------------------------------------------------------------

    def hyperparameters_optimization(self) -> None:
        if not self._mistransfer:
            super().hyperparameters_optimization()
            return
        # rl_zoo3's samplers see only the trial: bind this study's configured hyperparameters, so that every
        # sampled configuration is valid for the configured estimator (see sb3_mistransfer.zoo.search_space)
        samplers = _samplers()
        registered = samplers[self.algo]
        samplers[self.algo] = make_sampler(self.algo, self._hyperparams)
        if self.verbose > 0:
            ranges = search_ranges(self.algo, self._hyperparams)
            print("Search space: " + ", ".join(describe_dimension(name, *ranges[name]) for name in ranges))
        try:
            super().hyperparameters_optimization()
        finally:
            samplers[self.algo] = registered

    # -- saving -------------------------------------------------------------------------------------------------

    def save_trained_model(self, model: BaseAlgorithm) -> None:
        super().save_trained_model(model)
        if (
            self._mistransfer
            and isinstance(model, MISGPOMDP)
            and estimator_spec(model.estimator).transfer
            and model.dataset_size() > 0
        ):
            path = os.path.join(self.save_path, DATASET_FILE)
            model.save_dataset(path)
            print(f"Saved {model.dataset_size()} trajectories (sources and target batches) to {path}")


def register() -> None:
    """
    Make ``mis_gpomdp`` and ``gpomdp`` known to every ``rl_zoo3`` entry point of this process (idempotent).
    """
    algos = rl_zoo3.utils.ALGOS
    for name in ALGO_NAMES:
        algos[name] = MISGPOMDP
    # train, enjoy, exp_manager, record_video and push_to_hub import this same dict object; rebind defensively
    for module in (rl_zoo3, rl_zoo3.train, rl_zoo3.exp_manager):
        module.ALGOS = algos  # type: ignore[attr-defined]
    # each study binds its configured hyperparameters (MisTransferExperimentManager); these use the defaults
    _samplers().update({name: make_sampler(name) for name in ALGO_NAMES})
    rl_zoo3.hyperparams_opt.HYPERPARAMS_CONVERTER.update(mis_gpomdp=_identity_converter, gpomdp=_identity_converter)
    rl_zoo3.train.ExperimentManager = MisTransferExperimentManager  # type: ignore[misc]


def _with_default_config(argv: list[str]) -> list[str]:
    """Add ``-conf <the package's zoo_configs>/<algo>.yml`` when no ``-conf`` is given (see :func:`default_config`)."""
    parser = argparse.ArgumentParser(add_help=False)
    parser.add_argument("--algo", default="ppo")
    parser.add_argument("-conf", "--conf-file", default=None)
    known, _ = parser.parse_known_args(argv)
    if known.conf_file is None and known.algo in ALGO_NAMES:
        config = default_config(known.algo)
        if config is not None:
            print(f"Using the default config {config} (-conf FILE to choose another)")
            return [*argv, "-conf", str(config)]
    return argv


def _with_default_device(argv: list[str]) -> list[str]:
    parser = argparse.ArgumentParser(add_help=False)
    parser.add_argument("--device", default=None)
    known, _ = parser.parse_known_args(argv)
    return argv if known.device is not None else [*argv, "--device", "cpu"]


def _run(entry: Any, argv: Sequence[str] | None, prog: str, transform: Any) -> None:
    args = list(sys.argv[1:] if argv is None else argv)
    saved = sys.argv
    sys.argv = [prog, *transform(args)]
    try:
        entry()
    finally:
        sys.argv = saved


def train(argv: Sequence[str] | None = None) -> None:
    """
    ``rl_zoo3.train`` with ``mis_gpomdp`` and ``gpomdp`` registered: every rl_zoo3 train flag works.

    :param argv: command-line arguments (default ``sys.argv[1:]``)
    """
    register()
    _run(rl_zoo3.train.train, argv, "python -m sb3_mistransfer.train", _with_default_config)


def _import_enjoy() -> types.ModuleType:
    """
    Import ``rl_zoo3.enjoy``. It imports ``rl_zoo3.load_from_hub`` (only used to download agents from the
    Hugging Face hub), which needs ``requests``; without it, a stand-in that explains the problem is installed.
    """
    try:
        import rl_zoo3.load_from_hub
    except ImportError as error:
        stub = types.ModuleType("rl_zoo3.load_from_hub")
        reason = str(error)

        def download_from_hub(*args: Any, **kwargs: Any) -> None:
            raise ImportError(f"downloading agents from the hub needs rl_zoo3's optional dependencies ({reason})")

        stub.download_from_hub = download_from_hub  # type: ignore[attr-defined]
        sys.modules["rl_zoo3.load_from_hub"] = stub
    import rl_zoo3.enjoy

    return rl_zoo3.enjoy


def enjoy(argv: Sequence[str] | None = None) -> None:
    """
    ``rl_zoo3.enjoy`` with ``mis_gpomdp`` and ``gpomdp`` registered (``--device`` defaults to ``cpu``).

    :param argv: command-line arguments (default ``sys.argv[1:]``)
    """
    register()
    module = _import_enjoy()
    _run(module.enjoy, argv, "python -m sb3_mistransfer.enjoy", _with_default_device)


__all__ = [
    "ALGO_NAMES",
    "DATASET_FILE",
    "MisTransferExperimentManager",
    "default_config",
    "enjoy",
    "register",
    "saved_trajectories_path",
    "train",
]
