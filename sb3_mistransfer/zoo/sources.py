"""
The ``sources:`` hyperparameter of the zoo configs: a saved dataset or an inline spec built once and cached.

Accepted values (see ``docs/zoo.md``):

- ``null`` / absent: no source data (MISGPOMDP then reuses its own past batches only);
- a string: the path of a dataset saved with ``TrajectoryDataset.save`` / ``model.save_dataset``;
- a mapping: an inline spec, collected with :func:`sb3_mistransfer.collect_dataset`::

      sources:
        tasks: [{A: 0.8, B: 1.1}, {A: 1.2, B: 0.9}]     # or: sampler + n_tasks
        sampler: {A: [0.6, 1.4], B: [0.8, 1.2]}           # uniform ranges, one draw per task
        n_tasks: 5
        task_kwargs: {noise_std: 0.3}                     # fixed kwargs added to every task (optional)
        policy_params: [[-0.1], [-0.2], [-0.3]]           # behaviour parameters, one row per policy
        episodes_per_pair: 20
        seed: 0                                           # null: the run's --seed
        env_id: mistransfer/LQG1D-v0                      # default: the target env
        policy: LinearPolicy                              # default
        policy_kwargs: {features: identity}               # default: the algorithm's policy_kwargs
        cache: true                                       # default
        cache_dir: ~/.cache/sb3_mistransfer/sources       # default: $SB3_MISTRANSFER_CACHE or the XDG cache

- a list of the above: the datasets are merged.

An inline spec is resolved first (tasks drawn from the sampler, default behaviour kwargs filled in), the resolved
spec is hashed, and the dataset is cached as ``<cache_dir>/<env>-<hash>.npz`` (written to a temporary file and
renamed, with a ``.json`` sidecar holding the resolved spec). Every entry is validated before anything is
collected; a bad entry raises :class:`SourcesSpecError` (a ``ValueError``) whose message names the key.

This module does not import ``rl_zoo3``.
"""

import ast
import difflib
import hashlib
import json
import math
import os
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

import envs  # noqa: F401  (registers the mistransfer/* ids)
from sb3_mistransfer import __version__
from sb3_mistransfer.collection import collect_dataset
from sb3_mistransfer.common.distributions import density_for_spaces
from sb3_mistransfer.common.files import atomic_write
from sb3_mistransfer.dataset import FORMAT_VERSION, TrajectoryDataset

#: environment variable that overrides the default cache folder
CACHE_ENV_VAR = "SB3_MISTRANSFER_CACHE"
#: bump to invalidate every cached dataset (part of the hash)
CACHE_FORMAT = 1
#: keys of an inline spec and what they mean
SPEC_KEYS: dict[str, str] = {
    "env_id": "gymnasium id of the source tasks (default: the target env)",
    "tasks": "list of gym.make kwargs, one dict per source task",
    "sampler": "{kwarg: [low, high]} uniform ranges from which n_tasks tasks are drawn",
    "n_tasks": "number of tasks drawn from the sampler",
    "task_kwargs": "fixed gym.make kwargs added to every task",
    "policy_params": "behaviour parameter vectors, one list per policy",
    "episodes_per_pair": "episodes collected for every (task, policy) pair",
    "seed": "seed of the task sampler and of the collection (default 0; null: the run's seed)",
    "policy": "behaviour policy class (default LinearPolicy)",
    "policy_kwargs": "behaviour policy kwargs (default: the density kwargs of the algorithm's policy_kwargs)",
    "cache": "cache the built dataset on disk (default true)",
    "cache_dir": f"cache folder (default: ${CACHE_ENV_VAR}, else $XDG_CACHE_HOME or ~/.cache, /sb3_mistransfer/sources)",
}
#: per behaviour class, the learner's policy kwargs that it inherits (they change its density; the others only
#: matter to the learner), so that an MLP learner's ``net_arch`` does not reach linear behaviours
DENSITY_KEYS: dict[str, tuple[str, ...]] = {
    "LinearPolicy": ("features", "degree", "scale", "bias", "log_std_init"),
    "MlpPolicy": ("net_arch", "activation_fn", "log_std_init"),
}


class SourcesSpecError(ValueError):
    """A ``sources`` entry that cannot be used; the message starts with the offending key."""


def default_cache_dir() -> Path:
    """:return: ``$SB3_MISTRANSFER_CACHE``, else ``$XDG_CACHE_HOME/sb3_mistransfer/sources`` (``~/.cache`` by default)."""
    override = os.environ.get(CACHE_ENV_VAR)
    if override:
        return Path(os.path.expandvars(override)).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join("~", ".cache")
    return Path(os.path.expandvars(base)).expanduser() / "sb3_mistransfer" / "sources"


def parse_kwargs_string(text: str, where: str) -> dict[str, Any]:
    """
    Parse a kwargs string the way zoo configs write them (``"dict(features='polynomial', degree=3)"`` or
    ``"{'features': 'polynomial'}"``) without ``eval``: only literal values are accepted.

    :param text: the string
    :param where: key path used in error messages
    :return: the dict
    """
    try:
        node = ast.parse(text.strip(), mode="eval").body
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == "dict" and not node.args:
            if any(keyword.arg is None for keyword in node.keywords):
                raise ValueError("**kwargs are not supported")
            return {str(keyword.arg): ast.literal_eval(keyword.value) for keyword in node.keywords}
        value = ast.literal_eval(node)
    except (SyntaxError, ValueError) as error:
        raise SourcesSpecError(f"{where}: cannot parse {text!r} as literal keyword arguments ({error})") from error
    if not isinstance(value, dict):
        raise SourcesSpecError(f"{where}: expected a dict, got {text!r}")
    return value


def _kwargs_mapping(value: Any, where: str) -> dict[str, Any]:
    if value is None:
        return {}
    if isinstance(value, str):
        return parse_kwargs_string(value, where)
    if not isinstance(value, Mapping):
        raise SourcesSpecError(f"{where}: expected a mapping of keyword arguments, got {value!r}")
    return dict(value)


def _positive_int(value: Any, where: str) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer, float)) or int(value) != value or value < 1:
        raise SourcesSpecError(f"{where}: expected a positive integer, got {value!r}")
    return int(value)


def _finite_number(value: Any, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)) or not math.isfinite(value):
        raise SourcesSpecError(f"{where}: expected a finite number, got {value!r}")
    return float(value)


def _jsonable(value: Any, where: str) -> Any:
    try:
        return json.loads(json.dumps(value, allow_nan=False))
    except (TypeError, ValueError) as error:
        raise SourcesSpecError(f"{where}: values must be plain numbers, strings or lists ({error})") from error


def _unknown_key_message(key: Any, where: str) -> str:
    close = difflib.get_close_matches(str(key), list(SPEC_KEYS), n=1)
    hint = f" (did you mean {close[0]!r}?)" if close else ""
    return f"{where}.{key}: unknown key{hint}; allowed keys: {', '.join(SPEC_KEYS)}"


@dataclass(frozen=True)
class SourcesPlan:
    """
    A validated, fully resolved inline spec: everything that determines the dataset, plus where to cache it.

    :param env_id: gymnasium id of the source tasks
    :param tasks: gym.make kwargs of every task (sampled tasks already drawn)
    :param policy: behaviour policy class name
    :param policy_kwargs: behaviour density kwargs (canonical, defaults filled in)
    :param policy_params: behaviour parameter vectors
    :param episodes_per_pair: episodes per (task, policy) pair
    :param seed: collection seed
    :param cache: whether to cache on disk
    :param cache_dir: cache folder
    :param where: key path of the entry (for messages)
    """

    env_id: str
    tasks: list[dict[str, Any]]
    policy: str
    policy_kwargs: dict[str, Any]
    policy_params: list[list[float]]
    episodes_per_pair: int
    seed: int
    cache: bool = True
    cache_dir: Path = field(default_factory=default_cache_dir)
    where: str = "sources"

    def resolved(self) -> dict[str, Any]:
        """:return: the JSON content that determines the dataset (what is hashed)."""
        return {
            "cache_format": CACHE_FORMAT,
            "dataset_format": FORMAT_VERSION,
            "package_version": __version__,
            "env_id": self.env_id,
            "tasks": self.tasks,
            "policy": self.policy,
            "policy_kwargs": self.policy_kwargs,
            "policy_params": self.policy_params,
            "episodes_per_pair": self.episodes_per_pair,
            "seed": self.seed,
        }

    @property
    def key(self) -> str:
        """:return: SHA-256 of the canonical JSON of :meth:`resolved`."""
        canonical = json.dumps(self.resolved(), sort_keys=True, separators=(",", ":"), allow_nan=False)
        return hashlib.sha256(canonical.encode("utf-8")).hexdigest()

    @property
    def cache_path(self) -> Path:
        """:return: ``<cache_dir>/<env>-<hash[:16]>.npz``."""
        return self.cache_dir / f"{self.env_id.replace('/', '-')}-{self.key[:16]}.npz"

    @property
    def n_trajectories(self) -> int:
        return len(self.tasks) * len(self.policy_params) * self.episodes_per_pair

    def build(self) -> TrajectoryDataset:
        """:return: a freshly collected dataset (no cache involved)."""
        return collect_dataset(
            self.env_id,
            tasks=self.tasks,
            policy_params=self.policy_params,
            episodes_per_pair=self.episodes_per_pair,
            seed=self.seed,
            policy=self.policy,
            policy_kwargs=self.policy_kwargs,
        )

    def materialize(self, verbose: int = 1) -> TrajectoryDataset:
        """
        Load the cached dataset, or build it and cache it atomically.

        :param verbose: print what happened
        :return: the dataset
        """
        if not self.cache:
            return self._build_and_report(verbose)
        path = self.cache_path
        if path.exists():
            try:
                dataset = TrajectoryDataset.load(path)
                if dataset.n_trajectories != self.n_trajectories:
                    raise ValueError(f"{dataset.n_trajectories} trajectories instead of {self.n_trajectories}")
            except (OSError, ValueError) as error:
                print(f"{self.where}: ignoring unreadable cache file {path} ({error}); rebuilding")
            else:
                if verbose:
                    print(f"{self.where}: loaded {dataset} from cache {path}")
                return dataset
        dataset = self._build_and_report(verbose)
        try:
            dataset.save(path)
            _atomic_write_text(path.with_suffix(".json"), json.dumps(self.resolved(), indent=2, sort_keys=True) + "\n")
        except OSError as error:
            print(f"{self.where}: could not write the cache {path} ({error}); continuing without it")
        else:
            if verbose:
                print(f"{self.where}: cached at {path}")
        return dataset

    def _build_and_report(self, verbose: int) -> TrajectoryDataset:
        start = time.perf_counter()
        dataset = self.build()
        if verbose:
            print(f"{self.where}: collected {dataset} in {time.perf_counter() - start:.1f} s")
        return dataset


def _atomic_write_text(path: Path, text: str) -> None:
    atomic_write(path, lambda stream: stream.write(text.encode()))


def _check_task(env_id: str, task: dict[str, Any], where: str) -> gym.Env:
    try:
        return gym.make(env_id, **task)
    except TypeError as error:
        raise SourcesSpecError(f"{where}: {env_id} does not accept these task kwargs {task} ({error})") from error
    except (ValueError, AssertionError) as error:
        raise SourcesSpecError(f"{where}: invalid task {task} for {env_id} ({error})") from error


def _resolve_tasks(spec: Mapping[str, Any], seed: int, where: str) -> tuple[list[dict[str, Any]], str]:
    """:return: the task list and the key path that produced it (for messages)."""
    fixed = _jsonable(_kwargs_mapping(spec.get("task_kwargs"), f"{where}.task_kwargs"), f"{where}.task_kwargs")
    has_tasks, has_sampler = spec.get("tasks") is not None, spec.get("sampler") is not None
    if has_tasks == has_sampler:
        raise SourcesSpecError(
            f"{where}: give exactly one of 'tasks' (a list of task kwargs) or 'sampler' (uniform ranges, with 'n_tasks')"
        )
    if has_tasks:
        if "n_tasks" in spec:
            raise SourcesSpecError(f"{where}.n_tasks: only used with 'sampler' (the number of tasks is len(tasks))")
        tasks = spec["tasks"]
        if isinstance(tasks, (str, Mapping)) or not isinstance(tasks, Sequence) or len(tasks) == 0:
            raise SourcesSpecError(f"{where}.tasks: expected a non-empty list of dicts of task kwargs, got {tasks!r}")
        resolved = []
        for k, task in enumerate(tasks):
            task_where = f"{where}.tasks[{k}]"
            task = _jsonable(_kwargs_mapping(task, task_where), task_where)
            clash = sorted(set(task) & set(fixed))
            if clash:
                raise SourcesSpecError(f"{task_where}.{clash[0]}: also set in {where}.task_kwargs")
            resolved.append({**fixed, **task})
        return resolved, f"{where}.tasks"
    sampler = spec["sampler"]
    if not isinstance(sampler, Mapping) or len(sampler) == 0:
        raise SourcesSpecError(f"{where}.sampler: expected a mapping {{kwarg: [low, high]}}, got {sampler!r}")
    if "n_tasks" not in spec:
        raise SourcesSpecError(f"{where}.n_tasks: missing (required with 'sampler')")
    n_tasks = _positive_int(spec["n_tasks"], f"{where}.n_tasks")
    ranges: dict[str, tuple[float, float]] = {}
    for name, bounds in sampler.items():
        bounds_where = f"{where}.sampler.{name}"
        if name in fixed:
            raise SourcesSpecError(f"{bounds_where}: also set in {where}.task_kwargs")
        if isinstance(bounds, (str, Mapping)) or not isinstance(bounds, Sequence) or len(bounds) != 2:
            raise SourcesSpecError(f"{bounds_where}: expected [low, high], got {bounds!r}")
        low, high = (_finite_number(b, bounds_where) for b in bounds)
        if low > high:
            raise SourcesSpecError(f"{bounds_where}: low {low} is larger than high {high}")
        ranges[str(name)] = (low, high)
    rng = np.random.default_rng(seed)
    draws = {name: rng.uniform(low, high, size=n_tasks) for name, (low, high) in sorted(ranges.items())}
    tasks_drawn = [{**fixed, **{name: float(values[k]) for name, values in draws.items()}} for k in range(n_tasks)]
    return tasks_drawn, f"{where}.sampler"


def _resolve_policy_params(value: Any, n_params: int, description: str, where: str) -> list[list[float]]:
    if value is None:
        raise SourcesSpecError(f"{where}: missing (the behaviour parameter vectors, one list per policy)")
    if isinstance(value, (str, Mapping)) or not isinstance(value, Sequence) or len(value) == 0:
        raise SourcesSpecError(f"{where}: expected a non-empty list of parameter vectors, got {value!r}")
    rows: list[list[float]] = []
    for k, row in enumerate(value):
        if not isinstance(row, Sequence) or isinstance(row, str):
            if n_params == 1:  # a flat list of scalars for a one-parameter policy
                row = [row]
            else:
                raise SourcesSpecError(f"{where}[{k}]: expected a list of {n_params} numbers ({description}), got {row!r}")
        if len(row) != n_params:
            raise SourcesSpecError(f"{where}[{k}]: has {len(row)} entries but {description} has {n_params} parameters")
        rows.append([_finite_number(v, f"{where}[{k}]") for v in row])
    return rows


def _resolve_seed(spec: Mapping[str, Any], run_seed: int | None, where: str) -> int:
    if "seed" not in spec:
        return 0
    seed = spec["seed"]
    if seed is None:
        if run_seed is None:
            raise SourcesSpecError(f"{where}.seed: null means 'the run's seed', but no run seed is known here")
        return int(run_seed)
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise SourcesSpecError(f"{where}.seed: expected a non-negative integer or null, got {seed!r}")
    return int(seed)


def plan_inline(
    spec: Mapping[str, Any],
    env_id: str,
    run_seed: int | None = None,
    policy_kwargs: Mapping[str, Any] | None = None,
    where: str = "sources",
) -> SourcesPlan:
    """
    Validate and resolve one inline spec (no data is collected).

    :param spec: the mapping from the config
    :param env_id: target env id (default ``env_id`` of the spec)
    :param run_seed: the run's seed (used when ``seed: null``)
    :param policy_kwargs: the algorithm's policy_kwargs (default behaviour kwargs)
    :param where: key path for messages
    :return: the plan
    """
    for key in spec:
        if key not in SPEC_KEYS:
            raise SourcesSpecError(_unknown_key_message(key, where))
    # null means "not given" (handy for -params sources.n_tasks:None), except for seed where it means the run's seed
    spec = {key: value for key, value in spec.items() if value is not None or key == "seed"}
    source_env = spec.get("env_id", env_id)
    if not isinstance(source_env, str) or source_env not in gym.registry:
        close = difflib.get_close_matches(str(source_env), list(gym.registry), n=1)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        raise SourcesSpecError(f"{where}.env_id: {source_env!r} is not a registered gymnasium id{hint}")
    if "episodes_per_pair" not in spec:
        raise SourcesSpecError(f"{where}.episodes_per_pair: missing (episodes per (task, policy) pair)")
    episodes = _positive_int(spec["episodes_per_pair"], f"{where}.episodes_per_pair")
    seed = _resolve_seed(spec, run_seed, where)
    tasks, tasks_where = _resolve_tasks(spec, seed, where)
    policy = spec.get("policy", "LinearPolicy")
    if not isinstance(policy, str):
        raise SourcesSpecError(f"{where}.policy: expected a policy class name, got {policy!r}")
    if "policy_kwargs" in spec:
        behaviour_kwargs = _kwargs_mapping(spec["policy_kwargs"], f"{where}.policy_kwargs")
        kwargs_where = f"{where}.policy_kwargs"
    else:
        inherited = DENSITY_KEYS.get(policy, ("log_std_init",))
        behaviour_kwargs = {k: v for k, v in (policy_kwargs or {}).items() if k in inherited}
        kwargs_where = "policy_kwargs"
    first = None
    for k, task in enumerate(tasks):
        env = _check_task(source_env, task, f"{tasks_where}[{k}]" if tasks_where.endswith("tasks") else tasks_where)
        if first is None:
            first = (env.observation_space, env.action_space)
        env.close()
    assert first is not None
    obs_space, action_space = first
    if not isinstance(obs_space, gym.spaces.Box) or not isinstance(action_space, (gym.spaces.Box, gym.spaces.Discrete)):
        raise SourcesSpecError(
            f"{where}.env_id: {source_env} must have a Box observation space and a Box or Discrete action space"
        )
    try:
        family = density_for_spaces(policy, behaviour_kwargs, obs_space, action_space)
    except (TypeError, ValueError) as error:
        name = f"{where}.policy" if "policy class" in str(error) or "no known density" in str(error) else kwargs_where
        raise SourcesSpecError(f"{name}: {error}") from error
    features = {k: v for k, v in family.kwargs().items() if k != "log_std_init"}
    description = f"{policy} on {source_env} with {features}"
    params = _resolve_policy_params(spec.get("policy_params"), family.n_params, description, f"{where}.policy_params")
    cache = spec.get("cache", True)
    if not isinstance(cache, bool):
        raise SourcesSpecError(f"{where}.cache: expected true or false, got {cache!r}")
    cache_dir_value = spec.get("cache_dir")
    if cache_dir_value is None:
        cache_dir = default_cache_dir()
    elif isinstance(cache_dir_value, (str, os.PathLike)):
        cache_dir = Path(os.path.expandvars(os.fspath(cache_dir_value))).expanduser()
    else:
        raise SourcesSpecError(f"{where}.cache_dir: expected a folder path, got {cache_dir_value!r}")
    return SourcesPlan(
        env_id=source_env,
        tasks=tasks,
        policy=policy,
        policy_kwargs=family.kwargs(),
        policy_params=params,
        episodes_per_pair=episodes,
        seed=seed,
        cache=cache,
        cache_dir=cache_dir,
        where=where,
    )


SourceEntry = Path | SourcesPlan


def parse_sources(
    value: Any,
    env_id: str,
    run_seed: int | None = None,
    policy_kwargs: Mapping[str, Any] | None = None,
    where: str = "sources",
) -> list[tuple[str, SourceEntry]]:
    """
    Validate a ``sources`` value without collecting anything.

    :param value: ``None``, a dataset path, an inline spec, or a list of those
    :param env_id: target env id
    :param run_seed: the run's seed (for ``seed: null``)
    :param policy_kwargs: the algorithm's policy_kwargs
    :param where: key path for messages
    :return: ``(key path, entry)`` pairs; an entry is the path of a saved dataset or a resolved inline plan
    """
    if value is None:
        return []
    if isinstance(value, (str, os.PathLike)):
        text = os.fspath(value)
        if not text.strip():
            raise SourcesSpecError(f"{where}: empty dataset path")
        path = Path(os.path.expandvars(text)).expanduser()
        if not path.exists() and path.suffix != ".npz" and path.with_name(path.name + ".npz").exists():
            path = path.with_name(path.name + ".npz")
        if not path.is_file():
            raise SourcesSpecError(f"{where}: dataset file {text!r} does not exist (resolved to {path.absolute()})")
        return [(where, path)]
    if isinstance(value, Mapping):
        return [(where, plan_inline(value, env_id, run_seed, policy_kwargs, where))]
    if isinstance(value, Sequence) and not isinstance(value, bytes):
        if len(value) == 0:
            raise SourcesSpecError(f"{where}: empty list (use null for no sources)")
        entries: list[tuple[str, SourceEntry]] = []
        for k, item in enumerate(value):
            if item is None or (isinstance(item, Sequence) and not isinstance(item, (str, bytes))):
                raise SourcesSpecError(f"{where}[{k}]: expected a dataset path or an inline spec, got {item!r}")
            entries.extend(parse_sources(item, env_id, run_seed, policy_kwargs, f"{where}[{k}]"))
        return entries
    raise SourcesSpecError(f"{where}: expected a dataset path, an inline spec (mapping) or a list of them, got {value!r}")


def load_entry(entry: SourceEntry, verbose: int = 1, where: str = "sources") -> TrajectoryDataset:
    """
    :param entry: a dataset path or a plan
    :param verbose: print cache hits and builds
    :param where: key path for messages
    :return: the dataset
    """
    if isinstance(entry, SourcesPlan):
        return entry.materialize(verbose)
    try:
        dataset = TrajectoryDataset.load(entry)
    except (OSError, ValueError) as error:
        raise SourcesSpecError(f"{where}: cannot read dataset {entry} ({error})") from error
    if verbose:
        print(f"{where}: loaded {dataset} from {entry}")
    return dataset


def load_sources(
    value: Any,
    env_id: str,
    run_seed: int | None = None,
    policy_kwargs: Mapping[str, Any] | None = None,
    verbose: int = 1,
) -> TrajectoryDataset | None:
    """
    Turn a ``sources`` value into one dataset: validate every entry, then load or build (and cache) each, and merge.

    :param value: ``None``, a dataset path, an inline spec, or a list of those
    :param env_id: target env id
    :param run_seed: the run's seed (for ``seed: null``)
    :param policy_kwargs: the algorithm's policy_kwargs (default behaviour kwargs of inline specs)
    :param verbose: print cache hits and builds
    :return: the dataset, or ``None`` for no sources
    """
    entries = parse_sources(value, env_id, run_seed, policy_kwargs)
    if not entries:
        return None
    datasets = [load_entry(entry, verbose, where) for where, entry in entries]
    if len(datasets) == 1:
        return datasets[0]
    try:
        return datasets[0].merge(*datasets[1:])
    except ValueError as error:
        raise SourcesSpecError(f"sources: the entries cannot be merged ({error})") from error


__all__ = [
    "CACHE_ENV_VAR",
    "SPEC_KEYS",
    "SourcesPlan",
    "SourcesSpecError",
    "default_cache_dir",
    "load_entry",
    "load_sources",
    "parse_kwargs_string",
    "parse_sources",
    "plan_inline",
]
