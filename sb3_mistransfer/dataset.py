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
from pathlib import Path
from typing import IO, Any

import numpy as np

from sb3_mistransfer.common.components import ORIGINS as ORIGINS
from sb3_mistransfer.common.components import Component
from sb3_mistransfer.common.components import task_key as task_key
from sb3_mistransfer.common.distributions import density_family
from sb3_mistransfer.common.episodes import EPISODE_ARRAYS, EpisodeBatch
from sb3_mistransfer.common.files import atomic_write

FORMAT_NAME = "sb3_mistransfer.TrajectoryDataset"
#: 2: behaviour parameters are arrays (``policy_params``, ``policy_param_offsets``), not JSON lists; 1 still loads
FORMAT_VERSION = 2
_ARRAY_KEYS = (*EPISODE_ARRAYS, "component")
#: what a dataset file is, for the messages of :meth:`TrajectoryDataset.load`
FILE_DESCRIPTION = (
    "a TrajectoryDataset file is the .npz archive (a zip of numpy arrays: observations, actions, rewards, "
    "next_observations, lengths, terminated, truncated, component, policy_params, policy_param_offsets, and a "
    "JSON 'metadata' string) written by "
    "TrajectoryDataset.save or MISGPOMDP.save_dataset"
)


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


def __getattr__(name: str) -> Any:
    # collect_dataset lives in sb3_mistransfer.collection (it runs the envs); still importable from here
    if name == "collect_dataset":
        from sb3_mistransfer.collection import collect_dataset

        return collect_dataset
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
