"""
Trajectory datasets: whole episodes grouped in components (one behaviour policy in one task each).

A component j is the pair (theta_j, P_j) of the paper with the n_j episodes it generated. Arrays are padded to
the dataset horizon T; ``lengths`` gives each episode's number of valid steps. Actions are the *unclipped*
samples of the behaviour policy (its density is over them); the dynamics saw the clipped action.

Files are compressed ``.npz`` archives with the arrays and a JSON metadata string; nothing is pickled, and a
file is written to a temporary name and renamed, so a failing save never leaves a corrupt dataset behind.
"""

import errno
import json
import os
import zipfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import gymnasium as gym
import numpy as np

from envs.vec_env import FirstEpisodes, batching_problem
from sb3_mistransfer.common.distributions import (
    PolicyDensity,
    declared_policy_features,
    density_family,
    density_for_spaces,
    with_declared_features,
)
from sb3_mistransfer.common.episodes import EPISODE_ARRAYS, EpisodeBatch
from sb3_mistransfer.common.files import atomic_write
from sb3_mistransfer.common.tasks import env_identity
from sb3_mistransfer.common.transitions import env_actions

FORMAT_NAME = "sb3_mistransfer.TrajectoryDataset"
#: 2: behaviour parameters are arrays (``policy_params``, ``policy_param_offsets``), not JSON lists; 1 still loads
FORMAT_VERSION = 2
ORIGINS = ("source", "target")
_ARRAY_KEYS = (*EPISODE_ARRAYS, "component")
#: what a dataset file is, for the messages of :meth:`TrajectoryDataset.load`
FILE_DESCRIPTION = (
    "a TrajectoryDataset file is the .npz archive (a zip of numpy arrays: observations, actions, rewards, "
    "next_observations, lengths, terminated, truncated, component, policy_params, policy_param_offsets, and a "
    "JSON 'metadata' string) written by "
    "TrajectoryDataset.save or MISGPOMDP.save_dataset"
)


def _jsonable(value: Any, what: str) -> Any:
    try:
        return json.loads(json.dumps(value, allow_nan=False, default=_to_builtin))
    except (TypeError, ValueError) as error:
        raise ValueError(f"{what} must be JSON-serialisable with finite numbers: {error}") from error


def _to_builtin(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"object of type {type(value).__name__} is not JSON serialisable")


@dataclass(frozen=True)
class Component:
    """
    Metadata of one component: the behaviour policy and the task that generated its episodes.

    :param env_id: gymnasium id of the environment
    :param task: task parameters (``gym.make`` kwargs) of the episodes
    :param policy: behaviour policy class name (e.g. ``"LinearPolicy"``)
    :param policy_kwargs: its keyword arguments (density-relevant ones: features and std)
    :param policy_params: flat behaviour parameters theta_j
    :param origin: ``"source"`` (given data) or ``"target"`` (a batch collected by a learner in its target task)
    :param info: free JSON metadata (e.g. iteration, seed, horizon)
    """

    env_id: str
    task: dict[str, Any]
    policy: str
    policy_kwargs: dict[str, Any]
    policy_params: np.ndarray
    origin: str = "source"
    info: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not isinstance(self.env_id, str) or not self.env_id:
            raise ValueError(f"component env_id must be a non-empty string, got {self.env_id!r}")
        if not isinstance(self.task, Mapping):
            raise ValueError(f"component task must be a dict of task parameters, got {self.task!r}")
        if self.origin not in ORIGINS:
            raise ValueError(f"component origin must be one of {ORIGINS}, got {self.origin!r}")
        if self.policy_params is None:
            raise ValueError("component has no behaviour policy parameters (policy_params is None)")
        params = np.asarray(self.policy_params, dtype=np.float64).reshape(-1)
        if params.size == 0 or not np.all(np.isfinite(params)):
            raise ValueError(f"behaviour policy parameters must be a non-empty finite vector, got {self.policy_params!r}")
        object.__setattr__(self, "policy_params", params)
        object.__setattr__(self, "task", _jsonable(dict(self.task), "component task"))
        object.__setattr__(self, "policy_kwargs", _jsonable(dict(self.policy_kwargs or {}), "component policy_kwargs"))
        object.__setattr__(self, "info", _jsonable(dict(self.info), "component info"))

    @property
    def task_key(self) -> str:
        """Identity of the task (env id + parameters), used to match components with transition models."""
        return task_key(self.env_id, self.task)

    @property
    def params_summary(self) -> str:
        """The behaviour parameters for a message: all of a small vector, a digest of a network's."""
        params = self.policy_params
        if params.size <= 8:
            return str(params.tolist())
        return f"<{params.size} values, norm {float(np.linalg.norm(params)):.4g}, first {params[:3].tolist()}>"

    def to_json(self, with_params: bool = True) -> dict[str, Any]:
        """:param with_params: include the behaviour parameters as a JSON list (datasets store them as arrays)"""
        record = {
            "env_id": self.env_id,
            "task": self.task,
            "policy": self.policy,
            "policy_kwargs": self.policy_kwargs,
            "origin": self.origin,
            "info": self.info,
        }
        return record | {"policy_params": self.policy_params.tolist()} if with_params else record

    @classmethod
    def from_json(cls, data: Mapping[str, Any], policy_params: np.ndarray | None = None) -> "Component":
        """:param policy_params: the behaviour parameters when the record does not hold them (format 2)"""
        required = {"env_id", "task", "policy"} | ({"policy_params"} if policy_params is None else set())
        missing = required - set(data)
        if missing:
            raise ValueError(f"component metadata lacks {sorted(missing)}")
        return cls(
            env_id=data["env_id"],
            task=data["task"],
            policy=data["policy"],
            policy_kwargs=data.get("policy_kwargs", {}),
            policy_params=np.asarray(data["policy_params"] if policy_params is None else policy_params, dtype=np.float64),
            origin=data.get("origin", "source"),
            info=data.get("info", {}),
        )


def task_key(env_id: str, task: Mapping[str, Any]) -> str:
    """Canonical string of (env id, task parameters); two components share dynamics iff their keys are equal."""
    return json.dumps({"env_id": env_id, "task": _jsonable(dict(task), "task")}, sort_keys=True)


class TrajectoryDataset:
    """
    Whole trajectories grouped in components, padded to a common horizon: an
    :class:`~sb3_mistransfer.common.episodes.EpisodeBatch` (``episodes``) with a component index per episode.

    :param observations: ``(N, T, obs_dim)`` states s_t
    :param actions: ``(N, T, action_dim)`` unclipped actions a_t
    :param rewards: ``(N, T)`` rewards r_t as the behaviour task returned them
    :param next_observations: ``(N, T, obs_dim)`` next states s_{t+1} (the true last state of an episode, not a reset)
    :param lengths: ``(N,)`` valid steps per episode (1..T)
    :param terminated: ``(N,)`` whether each episode ended in a terminal state
    :param truncated: ``(N,)`` whether it was cut by a time limit
    :param component: ``(N,)`` component index of each episode
    :param components: metadata of the components (index = position)
    """

    def __init__(
        self,
        observations: np.ndarray,
        actions: np.ndarray,
        rewards: np.ndarray,
        next_observations: np.ndarray,
        lengths: np.ndarray,
        terminated: np.ndarray,
        truncated: np.ndarray,
        component: np.ndarray,
        components: Sequence[Component],
    ) -> None:
        self.episodes = EpisodeBatch(
            np.array(observations, dtype=np.float64),
            np.array(actions, dtype=np.float64),
            np.array(rewards, dtype=np.float64),
            np.array(next_observations, dtype=np.float64),
            np.array(lengths, dtype=np.int64),
            np.array(terminated, dtype=bool),
            np.array(truncated, dtype=bool),
        )
        self.component = np.array(component, dtype=np.int64)
        self.components = list(components)
        self._validate()

    @classmethod
    def from_batch(cls, episodes: EpisodeBatch, component: np.ndarray, components: Sequence[Component]) -> "TrajectoryDataset":
        """
        A dataset of the episodes of a batch (copied).

        :param episodes: the episodes
        :param component: ``(N,)`` component index of each episode
        :param components: metadata of the components
        """
        return cls(**episodes.arrays(), component=component, components=components)

    # -- shape and content checks -------------------------------------------------------------------------------

    def _validate(self) -> None:
        episodes = self.episodes
        episodes.check_shapes()
        n, horizon = episodes.n, episodes.horizon
        if self.component.shape != (n,):
            raise ValueError(f"component has shape {self.component.shape}, expected {(n,)}")
        if horizon < 1:
            raise ValueError("dataset horizon must be at least 1")
        if n and (self.lengths.min() < 1 or self.lengths.max() > horizon):
            raise ValueError(f"episode lengths must lie in [1, {horizon}], got [{self.lengths.min()}, {self.lengths.max()}]")
        if not self.components:
            if n:
                raise ValueError("trajectories are given but no component metadata")
        else:
            if n and (self.component.min() < 0 or self.component.max() >= len(self.components)):
                raise ValueError(f"component indices must lie in [0, {len(self.components) - 1}]")
            sizes = np.bincount(self.component, minlength=len(self.components))
            if np.any(sizes == 0):
                empty = [j for j in range(len(self.components)) if sizes[j] == 0]
                raise ValueError(f"components {empty} have no trajectories")
        bad = episodes.first_nonfinite()
        if bad is not None:
            raise ValueError(f"{bad[0]} contain non-finite values (first in trajectory {bad[1]})")
        episodes.zero_padding()
        for j, comp in enumerate(self.components):
            if not isinstance(comp, Component):
                raise TypeError(f"components[{j}] must be a Component, got {type(comp).__name__}")
            family = density_family(comp.policy, comp.policy_kwargs, episodes.obs_dim, episodes.action_dim)
            if comp.policy_params.shape[0] != family.n_params:
                raise ValueError(
                    f"component {j} ({comp.env_id} {comp.task}): behaviour parameters have {comp.policy_params.shape[0]} "
                    f"entries but policy {comp.policy} with {comp.policy_kwargs} has {family.n_params}"
                )

    # -- views --------------------------------------------------------------------------------------------------

    @property
    def observations(self) -> np.ndarray:
        return self.episodes.observations

    @property
    def actions(self) -> np.ndarray:
        return self.episodes.actions

    @property
    def rewards(self) -> np.ndarray:
        return self.episodes.rewards

    @property
    def next_observations(self) -> np.ndarray:
        return self.episodes.next_observations

    @property
    def lengths(self) -> np.ndarray:
        return self.episodes.lengths

    @property
    def terminated(self) -> np.ndarray:
        return self.episodes.terminated

    @property
    def truncated(self) -> np.ndarray:
        return self.episodes.truncated

    @property
    def n_trajectories(self) -> int:
        return self.episodes.n

    def __len__(self) -> int:
        return self.n_trajectories

    @property
    def n_components(self) -> int:
        return len(self.components)

    @property
    def horizon(self) -> int:
        return self.episodes.horizon

    @property
    def obs_dim(self) -> int:
        return self.episodes.obs_dim

    @property
    def action_dim(self) -> int:
        return self.episodes.action_dim

    @property
    def mask(self) -> np.ndarray:
        """``(N, T)`` True on valid steps."""
        return self.episodes.mask

    @property
    def component_sizes(self) -> np.ndarray:
        return np.bincount(self.component, minlength=self.n_components)

    def rows(self, j: int) -> np.ndarray:
        """Indices of the trajectories of component ``j`` in data order."""
        return np.flatnonzero(self.component == j)

    def episodes_of(self, j: int) -> EpisodeBatch:
        """:return: the episodes of component ``j`` (views of the dataset's arrays when its rows are contiguous)."""
        rows = self.rows(j)
        if rows.size and rows[-1] - rows[0] + 1 == rows.size:
            return self.episodes.select(slice(int(rows[0]), int(rows[-1]) + 1))
        return self.episodes.select(rows)

    def __repr__(self) -> str:
        return (
            f"TrajectoryDataset({self.n_trajectories} trajectories, {self.n_components} components, "
            f"horizon {self.horizon}, obs_dim {self.obs_dim}, action_dim {self.action_dim})"
        )

    def summary(self) -> list[dict[str, Any]]:
        """One row per component: env id, task, origin, behaviour parameters, episodes, mean return."""
        sizes = self.component_sizes
        returns = self.rewards.sum(axis=1)
        return [
            {
                "component": j,
                "env_id": c.env_id,
                "task": c.task,
                "origin": c.origin,
                "policy_params": c.policy_params.tolist() if c.policy_params.size <= 8 else c.params_summary,
                "episodes": int(sizes[j]),
                "mean_return": float(returns[self.component == j].mean()),
            }
            for j, c in enumerate(self.components)
        ]

    # -- transformations ----------------------------------------------------------------------------------------

    def with_horizon(self, horizon: int) -> "TrajectoryDataset":
        """
        A copy padded or cut to ``horizon`` steps; episodes cut short are marked truncated.

        :param horizon: new horizon
        :return: the new dataset
        """
        return TrajectoryDataset.from_batch(self.episodes.with_horizon(horizon), self.component, self.components)

    def copy(self) -> "TrajectoryDataset":
        return TrajectoryDataset.from_batch(self.episodes, self.component, self.components)

    def merge(self, *others: "TrajectoryDataset") -> "TrajectoryDataset":
        """
        Concatenate datasets (components are appended in order); horizons are padded to the longest.

        Usable as ``a.merge(b, c)`` or ``TrajectoryDataset.merge(a, b, c)``.

        :param others: datasets with the same observation and action dimensions
        :return: the merged dataset
        """
        datasets = [self, *others]
        for other in datasets:
            if not isinstance(other, TrajectoryDataset):
                raise TypeError(f"can only merge TrajectoryDataset objects, got {type(other).__name__}")
            if (other.obs_dim, other.action_dim) != (self.obs_dim, self.action_dim):
                raise ValueError(
                    f"cannot merge datasets with different spaces: obs_dim/action_dim {(self.obs_dim, self.action_dim)} "
                    f"vs {(other.obs_dim, other.action_dim)}"
                )
        offsets = np.cumsum([0] + [d.n_components for d in datasets[:-1]])
        component = np.concatenate([d.component + off for d, off in zip(datasets, offsets, strict=True)])
        components = [c for d in datasets for c in d.components]
        return TrajectoryDataset.from_batch(EpisodeBatch.concatenate([d.episodes for d in datasets]), component, components)

    def select_components(self, indices: Sequence[int]) -> "TrajectoryDataset":
        """
        A dataset with only the given components (renumbered in the given order).

        :param indices: component indices
        :return: the sub-dataset
        """
        indices = [int(j) for j in indices]
        rows = np.concatenate([self.rows(j) for j in indices]) if indices else np.empty(0, dtype=np.int64)
        remap = {j: k for k, j in enumerate(indices)}
        return TrajectoryDataset.from_batch(
            self.episodes.select(rows),
            np.array([remap[int(j)] for j in self.component[rows]], dtype=np.int64),
            [self.components[j] for j in indices],
        )

    # -- persistence --------------------------------------------------------------------------------------------

    def save(self, path: str | os.PathLike[str]) -> Path:
        """
        Write a compressed ``.npz`` (``.npz`` is appended when missing) atomically.

        :param path: destination file
        :return: the path written
        """
        path = Path(path)
        if path.suffix != ".npz":
            path = path.with_name(path.name + ".npz")
        self.write(path)
        return path

    def write(self, destination: str | os.PathLike[str] | IO[bytes]) -> None:
        """
        Write the ``.npz`` archive to exactly ``destination``: a path (atomically, whatever its suffix, for callers
        such as SB3's checkpoints that choose the file name) or a writable binary stream.

        :param destination: file path or binary stream
        """
        metadata = {
            "format": FORMAT_NAME,
            "format_version": FORMAT_VERSION,
            "components": [c.to_json(with_params=False) for c in self.components],
        }
        arrays: dict[str, Any] = self.episodes.arrays() | {"component": self.component}
        sizes = [c.policy_params.size for c in self.components]
        arrays["policy_params"] = np.concatenate([np.zeros(0), *(c.policy_params for c in self.components)])
        arrays["policy_param_offsets"] = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
        arrays["metadata"] = np.array(json.dumps(metadata))
        if isinstance(destination, (str, os.PathLike)):
            atomic_write(Path(destination), lambda stream: np.savez_compressed(stream, **arrays))
        else:
            np.savez_compressed(destination, **arrays)

    @classmethod
    def load(cls, path: str | os.PathLike[str] | IO[bytes]) -> "TrajectoryDataset":
        """
        Read a dataset written by :meth:`save` or :meth:`write` (no pickle is involved).

        :param path: the ``.npz`` file (``.npz`` may be left out of the name), or a readable binary stream of it
        :return: the dataset
        """
        if not isinstance(path, (str, os.PathLike)):
            return cls._read(path, "the stream")
        path = Path(path)
        if not path.exists() and path.suffix != ".npz" and path.with_name(path.name + ".npz").exists():
            path = path.with_name(path.name + ".npz")
        if not path.exists():
            tried = "" if path.suffix == ".npz" else f" (nor {path.name}.npz)"
            raise FileNotFoundError(errno.ENOENT, f"no dataset file {str(path)!r}{tried}: {FILE_DESCRIPTION}", str(path))
        if path.is_dir():
            raise IsADirectoryError(
                errno.EISDIR, f"{str(path)!r} is a folder, not a dataset file: {FILE_DESCRIPTION}", str(path)
            )
        return cls._read(path, str(path))

    @classmethod
    def _read(cls, source: Path | IO[bytes], path: str) -> "TrajectoryDataset":
        """:param path: what to call ``source`` in messages"""
        if not zipfile.is_zipfile(source):
            # np.load would try to unpickle it and advise allow_pickle=True: never do that with a dataset path
            if isinstance(source, Path):
                with open(source, "rb") as stream:
                    start = stream.read(16)
            else:
                source.seek(0)
                start = source.read(16)
            raise ValueError(
                f"{path} is not a readable TrajectoryDataset archive (it starts with {start!r}): {FILE_DESCRIPTION}"
            )
        if not isinstance(source, Path):
            source.seek(0)
        try:
            with np.load(source, allow_pickle=False) as archive:
                contents = {key: archive[key] for key in archive.files}
        except Exception as error:
            raise ValueError(f"{path} is not a readable TrajectoryDataset archive ({error}): {FILE_DESCRIPTION}") from error
        missing = [key for key in (*_ARRAY_KEYS, "metadata") if key not in contents]
        if missing:
            raise ValueError(f"{path} is not a TrajectoryDataset archive: missing {missing}; {FILE_DESCRIPTION}")
        try:
            metadata = json.loads(str(contents["metadata"]))
        except json.JSONDecodeError as error:
            raise ValueError(f"{path}: corrupt metadata: {error}") from error
        if not isinstance(metadata, dict):
            raise ValueError(f"{path}: corrupt metadata: expected a JSON object, got {type(metadata).__name__}")
        if metadata.get("format") != FORMAT_NAME:
            raise ValueError(f"{path} is not a TrajectoryDataset archive (format {metadata.get('format')!r})")
        if metadata.get("format_version", 0) > FORMAT_VERSION:
            raise ValueError(
                f"{path} was written by a newer sb3_mistransfer (format version {metadata['format_version']} > "
                f"{FORMAT_VERSION})"
            )
        if not isinstance(metadata.get("components"), list) or not all(isinstance(c, dict) for c in metadata["components"]):
            raise ValueError(f"{path}: corrupt metadata: 'components' must be a list of component records")
        records = metadata["components"]
        if metadata.get("format_version", 0) < 2:  # format 1: the parameters are JSON lists in the records
            return cls(**{key: contents[key] for key in _ARRAY_KEYS}, components=[Component.from_json(c) for c in records])
        params = _component_params(path, contents, len(records))
        components = [Component.from_json(c, p) for c, p in zip(records, params, strict=True)]
        return cls(**{key: contents[key] for key in _ARRAY_KEYS}, components=components)

    # -- construction from episodes -----------------------------------------------------------------------------

    @classmethod
    def from_episodes(
        cls, episodes: Sequence[Mapping[str, np.ndarray]], component_of: Sequence[int], components: Sequence[Component]
    ) -> "TrajectoryDataset":
        """
        Build a dataset from per-episode arrays.

        :param episodes: each with ``observations (L, obs_dim)``, ``actions (L, action_dim)``, ``rewards (L,)``,
            ``next_observations (L, obs_dim)``, ``terminated`` and ``truncated``
        :param component_of: component index of each episode
        :param components: component metadata
        :return: the dataset
        """
        if len(episodes) != len(component_of):
            raise ValueError(f"{len(episodes)} episodes but {len(component_of)} component indices")
        if not episodes:
            raise ValueError("no episodes given")
        first = episodes[0]
        obs_dim = np.asarray(first["observations"]).reshape(len(first["rewards"]), -1).shape[1]
        action_dim = np.asarray(first["actions"]).reshape(len(first["rewards"]), -1).shape[1]
        lengths = np.array([len(e["rewards"]) for e in episodes], dtype=np.int64)
        batch = EpisodeBatch.empty(len(episodes), int(lengths.max()), obs_dim, action_dim)
        for i, episode in enumerate(episodes):
            length = lengths[i]
            batch.observations[i, :length] = np.asarray(episode["observations"], dtype=np.float64).reshape(length, obs_dim)
            batch.actions[i, :length] = np.asarray(episode["actions"], dtype=np.float64).reshape(length, action_dim)
            batch.rewards[i, :length] = episode["rewards"]
            batch.next_observations[i, :length] = np.asarray(episode["next_observations"], dtype=np.float64).reshape(
                length, obs_dim
            )
            batch.terminated[i] = bool(episode["terminated"])
            batch.truncated[i] = bool(episode["truncated"])
        batch.lengths[:] = lengths
        return cls.from_batch(batch, np.asarray(component_of), components)


def _episode_horizon(env: gym.Env) -> int:
    horizon = env.spec.max_episode_steps if env.spec is not None else None
    if horizon is None or horizon <= 0:
        raise ValueError(
            f"environment {env.spec.id if env.spec else env} has no finite horizon; pass max_episode_steps in the task"
        )
    return int(horizon)


def _component_params(path: str, contents: Mapping[str, np.ndarray], n_components: int) -> list[np.ndarray]:
    """The behaviour parameters of format 2: one flat array cut at ``policy_param_offsets``."""
    if "policy_params" not in contents or "policy_param_offsets" not in contents:
        raise ValueError(f"{path} is not a TrajectoryDataset archive: missing policy_params arrays; {FILE_DESCRIPTION}")
    flat, offsets = contents["policy_params"], contents["policy_param_offsets"]
    if (
        flat.ndim != 1
        or offsets.ndim != 1
        or offsets.shape[0] != n_components + 1
        or not np.issubdtype(offsets.dtype, np.integer)
        or offsets[0] != 0
        or offsets[-1] != flat.shape[0]
        or np.any(np.diff(offsets) < 1)
    ):
        raise ValueError(
            f"{path}: corrupt behaviour parameters: {flat.shape[0]} values cut at offsets {offsets[:5].tolist()}... "
            f"do not give one non-empty vector to each of {n_components} components"
        )
    return [flat[offsets[j] : offsets[j + 1]] for j in range(n_components)]


def collect_dataset(
    env_id: str,
    tasks: Sequence[Mapping[str, Any]],
    policy_params: Sequence[Sequence[float]] | np.ndarray,
    episodes_per_pair: int,
    seed: int | None = None,
    policy: str = "LinearPolicy",
    policy_kwargs: Mapping[str, Any] | None = None,
) -> TrajectoryDataset:
    """
    Collect source data: ``episodes_per_pair`` episodes for every (task, behaviour parameters) pair.

    Each pair becomes one component. Episodes are generated in the real environment ``gym.make(env_id, **task)``
    with actions sampled from the behaviour policy's density (clipped to the action space for the env, stored
    unclipped). When the env has a batched version (every ``mistransfer/*`` id, see :mod:`envs.vec_env`), the
    episodes of every (task, policy) pair run at once, as the copies of one :class:`envs.vec_env.FirstEpisodes`:
    the same transitions as ``gym.make(env_id, **task)``, one pass over all tasks per time step.

    Seeding: task ``k`` gets child ``k`` of ``SeedSequence(seed)``, spawned into an env stream and a policy stream.
    Batched: the episodes of the task are copies ``i = p * episodes_per_pair + e`` (policy ``p``, episode ``e``)
    seeded from the env stream (copy ``i`` is reset with ``envs.vec_env.copy_seeds(env_stream, n)[i]``) and one
    generator of the policy stream draws every copy's action noise (one ``(n, action_dim)`` draw per step while any
    episode of the task runs), so the data are those of one ``envs.make_vec_env(env_id, n, env_stream, **task)`` per
    task, whichever tasks share the pass. Otherwise policy ``p`` gets child ``p`` of each
    stream: its episodes run one after the other in one env reset with that env seed, its actions drawn from that
    policy generator. The dataset is reproducible and no two generators share a stream.

    Each component records the task identity of its env (:mod:`sb3_mistransfer.common.tasks`: the env's
    ``gym.make`` kwargs with the entry point's defaults, then its ``task`` attribute), which a learner compares with
    its target's to tell its own dynamics from other tasks.

    :param env_id: gymnasium id (its package must be imported, e.g. ``import envs``)
    :param tasks: ``gym.make`` kwargs per source task (``max_episode_steps`` allowed)
    :param policy_params: flat behaviour parameters theta_j, one row per policy
    :param episodes_per_pair: episodes per (task, policy) pair
    :param seed: random seed
    :param policy: behaviour policy class name
    :param policy_kwargs: its keyword arguments (features, std); a linear policy without feature arguments uses the
        env's declared ``policy_features`` when it has them (minigolf), else the observation itself
    :return: the dataset
    """
    if isinstance(tasks, Mapping) or not isinstance(tasks, Sequence) or len(tasks) == 0:
        raise ValueError("tasks must be a non-empty list of dicts of gym.make kwargs")
    for k, task in enumerate(tasks):
        if not isinstance(task, Mapping):
            raise ValueError(f"tasks[{k}] must be a dict of gym.make kwargs, got {task!r}")
    if int(episodes_per_pair) != episodes_per_pair or episodes_per_pair < 1:
        raise ValueError(f"episodes_per_pair must be a positive integer, got {episodes_per_pair!r}")
    episodes_per_pair = int(episodes_per_pair)
    params = np.asarray(policy_params, dtype=np.float64)
    if params.ndim == 1:
        raise ValueError("policy_params must be a list of parameter vectors, e.g. [[-0.1], [-0.2]]")
    if params.ndim != 2 or params.shape[0] == 0 or not np.all(np.isfinite(params)):
        raise ValueError(f"policy_params must be a non-empty 2-D array of finite values, got shape {params.shape}")
    task_seeds = np.random.SeedSequence(seed).spawn(len(tasks))
    blocks: dict[int, EpisodeBatch] = {}
    components: list[Component] = []
    batched: list[_BatchedTask] = []
    for k, task in enumerate(tasks):
        make_kwargs = dict(task)
        env = gym.make(env_id, **make_kwargs)
        try:
            horizon = _episode_horizon(env)
            obs_space, action_space = env.observation_space, env.action_space
            if not isinstance(obs_space, gym.spaces.Box) or not isinstance(
                action_space, (gym.spaces.Box, gym.spaces.Discrete)
            ):
                raise ValueError(f"{env_id} must have a Box observation space and a Box or Discrete action space")
            kwargs = with_declared_features(policy, policy_kwargs, declared_policy_features(env))
            family = density_for_spaces(policy, kwargs, obs_space, action_space)
            if params.shape[1] != family.n_params:
                raise ValueError(
                    f"policy_params rows have {params.shape[1]} entries but {policy} with {dict(kwargs or {})} on "
                    f"{env_id} has {family.n_params} parameters"
                )
            # The task identity the learner compares with its target's (env.spec kwargs, then a `task` attribute).
            recorded_task = env_identity(env)[1]
            env_seed, policy_seed = task_seeds[k].spawn(2)
            if batching_problem(env) is None:
                batched.append(_BatchedTask(k, make_kwargs, horizon, family, env_seed, policy_seed))
            else:
                blocks[k] = _collect_sequential(env, horizon, family, params, episodes_per_pair, env_seed, policy_seed)
        finally:
            env.close()
        for theta in params:
            components.append(
                Component(
                    env_id=env_id,
                    task=recorded_task,
                    policy=policy,
                    policy_kwargs=family.kwargs(),
                    policy_params=theta,
                    origin="source",
                    info={"max_episode_steps": horizon},
                )
            )
    if batched:
        blocks.update(_collect_batched(env_id, batched, params, episodes_per_pair))
    return _assemble([blocks[k] for k in range(len(tasks))], components, episodes_per_pair)


@dataclass
class _BatchedTask:
    """A task whose episodes run in the batched pass, with its seeds."""

    index: int
    make_kwargs: dict[str, Any]
    horizon: int
    family: PolicyDensity
    env_seed: np.random.SeedSequence
    policy_seed: np.random.SeedSequence


def _collect_batched(
    env_id: str, tasks: list[_BatchedTask], params: np.ndarray, episodes_per_pair: int
) -> dict[int, EpisodeBatch]:
    """
    The episodes of every (task, policy) pair in one batched simulation (:class:`envs.vec_env.FirstEpisodes`): copy
    ``p * episodes_per_pair + e`` of a task runs policy ``p``; each time step samples every task's actions with its
    own policy generator (one ``(n, action_dim)`` draw per task while any of its episodes runs) and steps every
    running copy of every task.
    """
    n = params.shape[0] * episodes_per_pair
    family = tasks[0].family  # the same for every task of the env (its spaces are)
    simulation = FirstEpisodes(env_id, [t.make_kwargs for t in tasks], [n] * len(tasks), [t.env_seed for t in tasks])
    rngs = [np.random.default_rng(t.policy_seed) for t in tasks]
    policy_of_copy = np.repeat(np.arange(params.shape[0]), episodes_per_pair)
    horizon = max(t.horizon for t in tasks)
    total = simulation.n
    block = EpisodeBatch.empty(total, horizon, family.obs_dim, family.action_dim)
    action_shape: tuple[int, ...] = tuple(simulation.action_space.shape or ())
    obs = simulation.reset()
    actions = np.zeros((total, family.action_dim))
    for t in range(horizon):
        running = simulation.running.copy()
        for rng, task_rows in zip(rngs, simulation.rows, strict=True):
            if running[task_rows].any():
                actions[task_rows] = family.sample_per_row(params, policy_of_copy, obs[task_rows], rng)
        clipped = np.clip(actions, simulation.action_low, simulation.action_high).reshape((total, *action_shape))
        # whole columns: the simulation returns zeros for the finished episodes, whose padding stays zero
        next_obs, block.rewards[:, t], terminated, truncated = simulation.step(clipped)
        block.observations[:, t] = np.where(running[:, None], obs, 0.0)
        block.actions[:, t] = np.where(running[:, None], actions, 0.0)
        block.next_observations[:, t] = next_obs
        block.lengths += running
        block.terminated |= terminated
        block.truncated |= truncated
        if not simulation.running.any():
            break
        obs = next_obs
    if simulation.running.any():  # cannot happen: the time limit ends every episode by its task's horizon
        raise RuntimeError(f"{int(simulation.running.sum())} episodes did not end within the horizon {horizon}")
    return {task.index: block.select(rows) for task, rows in zip(tasks, simulation.rows, strict=True)}


def _collect_sequential(
    env: gym.Env,
    horizon: int,
    family: PolicyDensity,
    params: np.ndarray,
    episodes_per_pair: int,
    env_seed: np.random.SeedSequence,
    policy_seed: np.random.SeedSequence,
) -> EpisodeBatch:
    """Episodes one at a time in ``env`` (for envs without a batched version)."""
    n_policies = params.shape[0]
    block = EpisodeBatch.empty(n_policies * episodes_per_pair, horizon, family.obs_dim, family.action_dim)
    for p, (env_child, policy_child) in enumerate(zip(env_seed.spawn(n_policies), policy_seed.spawn(n_policies), strict=True)):
        reset_seed = int(env_child.generate_state(1)[0])
        rng = np.random.default_rng(policy_child)
        for episode in range(episodes_per_pair):
            row = p * episodes_per_pair + episode
            _run_episode(env, family, params[p], rng, reset_seed if episode == 0 else None, block, row)
    return block


def _run_episode(
    env: gym.Env,
    family: PolicyDensity,
    theta: np.ndarray,
    rng: np.random.Generator,
    seed: int | None,
    block: EpisodeBatch,
    row: int,
) -> None:
    obs, _ = env.reset(seed=seed)
    env_action = env_actions(env.action_space)
    sample = family.sampler(theta)
    terminated = truncated = False
    t = 0
    while not (terminated or truncated):
        flat_obs = np.asarray(obs, dtype=np.float64).reshape(-1)
        action = sample(flat_obs[None], rng)[0]
        next_obs, reward, terminated, truncated, _ = env.step(env_action(action))
        block.observations[row, t] = flat_obs
        block.actions[row, t] = action
        block.rewards[row, t] = float(reward)
        block.next_observations[row, t] = np.asarray(next_obs, dtype=np.float64).reshape(-1)
        obs = next_obs
        t += 1
    block.lengths[row] = t
    # As SB3's VecEnvs report it: an episode that terminates at the time limit counts as terminated only.
    block.terminated[row] = bool(terminated)
    block.truncated[row] = bool(truncated) and not terminated


def _assemble(blocks: list[EpisodeBatch], components: list[Component], episodes_per_pair: int) -> TrajectoryDataset:
    """One dataset padded to the longest episode (as ``from_episodes``), components in (task, policy) order."""
    horizon = max(int(b.lengths.max()) for b in blocks)
    component = np.repeat(np.arange(len(components)), episodes_per_pair)
    return TrajectoryDataset.from_batch(EpisodeBatch.concatenate(blocks, horizon), component, components)
