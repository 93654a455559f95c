"""Batched simulation of the ``mistransfer/*`` envs as one Stable-Baselines3 ``VecEnv``.

:class:`MisTransferVecEnv` steps ``n_envs`` copies of one task as ``(n_envs, dim)`` arrays with the task's own
vectorised pieces (``transition_model.sample``, ``reward_fn``, ``is_terminal``, ``initial_states``), the very code
``env.step`` and ``env.reset`` of the gymnasium env run on one row, so batched and single simulation cannot diverge.
Everything else follows SB3's ``DummyVecEnv`` over ``Monitor(gym.make(env_id, **task))``: auto-reset, ``dones``,
``info["TimeLimit.truncated"]``, ``info["terminal_observation"]`` and the ``Monitor`` statistics
``info["episode"] = {"r", "l", "t"}`` of every finished episode.

Seeding: copy ``i`` owns a numpy generator. ``seed(s)`` (``s`` an integer or a ``np.random.SeedSequence``) spawns
``SeedSequence(s).spawn(n_envs)`` and turns child ``i`` into a 128-bit integer ``seeds[i]``; at the next ``reset``
copy ``i`` gets exactly the generator ``gym.make(env_id, **task).reset(seed=seeds[i])`` would create, and its
initial states and transition noise are drawn from it, row by row, in the order the single env draws them. Copy
``i`` therefore replays that single env step for step when given the same actions (auto-resets included: they
continue the copy's stream, as ``reset()`` without a seed does), and no two copies, nor two VecEnvs seeded with
different integers, share a stream (SB3's ``seed + i`` would make ``seed(0)`` and ``seed(1)`` share
``n_envs - 1`` streams).
"""

import copy
import itertools
import time
from collections.abc import Mapping, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.utils.seeding import np_random
from gymnasium.wrappers import OrderEnforcing, PassiveEnvChecker, TimeLimit
from stable_baselines3.common.env_util import is_wrapped
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvIndices, VecEnvObs, VecEnvStepReturn

from envs.common import MisTransferEnv
from envs.streams import CopyStreams

#: wrappers ``gym.make`` may add around a batchable env (they change nothing the batch has to reproduce but the time limit)
_STANDARD_WRAPPERS = (PassiveEnvChecker, OrderEnforcing, TimeLimit)
#: attributes that differ between copies; every other attribute is the task's, shared by all copies
_PER_COPY_ATTRIBUTES = ("state", "np_random")


def batching_problem(env: gym.Env) -> str | None:
    """
    Why ``env`` (as returned by ``gym.make``) cannot be simulated by :class:`MisTransferVecEnv`, if it cannot.

    :param env: a gymnasium env
    :return: ``None`` when it can, else the reason
    """
    layer = env
    while isinstance(layer, gym.Wrapper):
        if not isinstance(layer, _STANDARD_WRAPPERS):
            return f"it is wrapped in {type(layer).__name__}"
        layer = layer.env
    unwrapped = env.unwrapped
    if not isinstance(unwrapped, MisTransferEnv):
        return f"{type(unwrapped).__name__} is not a MisTransferEnv"
    for method in ("step", "reset", "_initial_state"):
        if getattr(type(unwrapped), method) is not getattr(MisTransferEnv, method):
            return f"{type(unwrapped).__name__} overrides {method}"
    return None


def _time_limit(env: gym.Env) -> int | None:
    layer = env
    while isinstance(layer, gym.Wrapper):
        if isinstance(layer, TimeLimit):
            return int(layer._max_episode_steps)
        layer = layer.env
    return None


def copy_seeds(seed: int | np.random.SeedSequence | None, n: int) -> list[int]:
    """
    The integer reset seeds of ``n`` copies: child ``i`` of ``SeedSequence(seed)`` as a 128-bit integer.

    :param seed: an integer, a ``SeedSequence`` (spawned from, so it advances), or None for fresh entropy
    :param n: number of copies
    :return: ``n`` distinct seeds
    """
    if isinstance(seed, np.random.SeedSequence):
        sequence = seed
    elif seed is None or (isinstance(seed, (int, np.integer)) and not isinstance(seed, bool) and seed >= 0):
        sequence = np.random.SeedSequence(None if seed is None else int(seed))
    else:
        raise ValueError(f"seed must be a non-negative integer, a numpy SeedSequence or None, got {seed!r}")
    seeds = []
    for child in sequence.spawn(n):
        low, high = (int(word) for word in child.generate_state(2, np.uint64))
        seeds.append(low | (high << 64))
    return seeds


def _action_bounds(space: gym.Space) -> tuple[np.ndarray, np.ndarray]:
    """
    :param space: an env's action space
    :return: its flat float64 bounds; ``±inf`` for a ``Discrete`` space, whose actions are indices that are never
        clipped (the transition model refuses any value that is not one)
    """
    if isinstance(space, gym.spaces.Discrete):
        return np.full(1, -np.inf), np.full(1, np.inf)
    return (
        np.asarray(space.low, dtype=np.float64).reshape(-1),  # type: ignore[attr-defined]
        np.asarray(space.high, dtype=np.float64).reshape(-1),  # type: ignore[attr-defined]
    )


def _layout(env: gym.Env) -> tuple[Any, ...]:
    return env.observation_space.shape, env.observation_space.dtype, env.action_space.shape


def step_rows(
    task: MisTransferEnv, states: np.ndarray, actions: np.ndarray, streams: CopyStreams
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """
    One step of a batch of copies of a task, with the task's vectorised pieces (what ``env.step`` runs on one row).

    :param task: the unwrapped env of the task
    :param states: ``(n, obs_dim)`` float64 states
    :param actions: ``(n, action_dim)`` float64 actions (the dynamics clip them)
    :param streams: one generator per row
    :return: next states ``(n, obs_dim)``, float64 rewards ``(n,)`` and terminal flags ``(n,)``
    """
    next_states = task.transition_model.sample(states, actions, streams)
    rewards = np.asarray(task.reward_fn(states, actions, next_states), dtype=np.float64)
    return next_states, rewards, np.asarray(task.is_terminal(next_states), dtype=bool)


def _flat_actions(actions: Any, n: int, action_dim: int, action_shape: Any) -> np.ndarray:
    flat = np.asarray(actions, dtype=np.float64)
    if flat.size != n * action_dim or flat.shape[0] != n:
        raise ValueError(f"actions must have shape ({n}, *{action_shape}), got {flat.shape}")
    flat = flat.reshape(n, action_dim)
    if not np.isfinite(flat).all():
        bad = np.flatnonzero(~np.isfinite(flat).all(axis=1)).tolist()
        raise ValueError(f"actions must be finite; copies {bad} got {flat[bad].tolist()}")
    return flat


class MisTransferVecEnv(VecEnv):
    """
    ``n_envs`` copies of one ``mistransfer/*`` task, simulated as arrays (see the module docstring for seeding).

    ``get_attr`` answers like ``DummyVecEnv`` over ``gym.make(env_id, **task)`` (``spec``, ``task``,
    ``transition_model``, ``reward_fn``, ``gamma``, ``horizon``, ``unwrapped``, ...: the task's, the same for
    every copy), except ``state`` and ``np_random``, which are per copy. ``set_attr`` sets a task attribute for all
    copies at once (on the unwrapped env when it has the attribute, so e.g. a new ``transition_model`` changes the
    dynamics); a subset of copies is refused. ``env_method`` calls a method of the task (``render`` renders each
    copy; ``reset``/``step`` are refused, use the VecEnv's). Rewards are float64 (``DummyVecEnv`` rounds them to
    float32); actions are not clipped here, the dynamics clip them exactly as the single env does.

    :param env_id: a registered ``mistransfer/*`` id (or any id whose env is a plain :class:`MisTransferEnv`)
    :param n_envs: number of copies
    :param task: ``gym.make`` keyword arguments of the task (``max_episode_steps`` and ``render_mode`` allowed)
    :param monitor: add the ``Monitor`` statistics ``info["episode"]`` to finished episodes (as SB3 does for single
        envs); turn off to wrap the VecEnv in ``VecMonitor`` instead (e.g. to write a ``monitor.csv``)
    """

    def __init__(self, env_id: str, n_envs: int = 1, task: Mapping[str, Any] | None = None, monitor: bool = True) -> None:
        if isinstance(n_envs, bool) or not isinstance(n_envs, (int, np.integer)) or n_envs < 1:
            raise ValueError(f"n_envs must be a positive integer, got {n_envs!r}")
        if task is not None and not isinstance(task, Mapping):
            raise ValueError(f"task must be a dict of gym.make kwargs, got {task!r}")
        self.env_id = env_id
        self.task_kwargs = dict(task or {})
        env = gym.make(env_id, **self.task_kwargs)
        problem = batching_problem(env)
        if problem is not None:
            env.close()
            raise ValueError(f"{env_id} has no batched version: {problem}")
        self.env = env
        self._unwrapped: MisTransferEnv = env.unwrapped  # type: ignore[assignment]
        self.max_episode_steps = _time_limit(env)
        self.monitor = bool(monitor)
        super().__init__(int(n_envs), env.observation_space, env.action_space)
        self.metadata = env.metadata
        n = self.num_envs
        self._obs_dim = int(np.prod(self.observation_space.shape))  # type: ignore[arg-type]
        self._obs_shape: tuple[int, ...] = tuple(self.observation_space.shape)  # type: ignore[arg-type]
        self._obs_dtype = self.observation_space.dtype
        self._action_dim = int(np.prod(self.action_space.shape))  # type: ignore[arg-type]
        self._pending_seeds: list[int] | None = None
        self._generators: list[np.random.Generator] | None = None
        self._streams: CopyStreams | None = None
        self._states: np.ndarray | None = None
        self._actions: np.ndarray | None = None
        self._elapsed = np.zeros(n, dtype=np.int64)
        self._episode_returns = np.zeros(n)
        self.t_start = time.time()

    # -- seeding ------------------------------------------------------------------------------------------------

    def seed(self, seed: int | np.random.SeedSequence | None = None) -> Sequence[int | None]:
        """
        Seed every copy at the next ``reset``: copy ``i`` gets the reset seed ``copy_seeds(seed, n_envs)[i]``.

        :param seed: an integer, a ``SeedSequence``, or None (fresh entropy)
        :return: the copies' reset seeds
        """
        seeds = copy_seeds(seed, self.num_envs)
        self._pending_seeds = seeds
        return list(seeds)

    # -- VecEnv API ---------------------------------------------------------------------------------------------

    def reset(self) -> VecEnvObs:
        n = self.num_envs
        if self._pending_seeds is not None or self._generators is None:
            seeds = self._pending_seeds if self._pending_seeds is not None else copy_seeds(None, n)
            self._generators = [np_random(s)[0] for s in seeds]
            self._streams = CopyStreams(self._generators)
            self._pending_seeds = None
        states = np.empty((n, self._obs_dim))
        given = [k for k in range(n) if self._options[k].get("initial_state") is not None]
        for k in given:
            states[k] = self._unwrapped.check_initial_state(self._options[k]["initial_state"]).reshape(-1)
        drawn = [k for k in range(n) if self._options[k].get("initial_state") is None]
        if drawn:
            states[drawn] = self._draw_initial_states(drawn)
        self._states = states
        self._elapsed[:] = 0
        self._episode_returns[:] = 0.0
        self.reset_infos = [{} for _ in range(n)]
        self._reset_seeds()
        self._reset_options()
        return self._observations(states)

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = actions

    def step_wait(self) -> VecEnvStepReturn:
        if self._states is None or self._streams is None:
            raise RuntimeError("Call reset() before step()")
        n, u = self.num_envs, self._unwrapped
        actions = _flat_actions(self._actions, n, self._action_dim, self.action_space.shape)
        states = self._states
        next_states, rewards, terminated = step_rows(u, states, actions, self._streams)
        self._elapsed += 1
        if self.max_episode_steps is None:
            dones = terminated
        else:
            dones = terminated | (self._elapsed >= self.max_episode_steps)
        self._episode_returns += rewards
        observations = self._observations(next_states)
        if not dones.any():
            self._states = next_states
            return observations, rewards, dones, [{"TimeLimit.truncated": False} for _ in range(n)]
        # As DummyVecEnv over Monitor(gym.make(...)): Monitor's "episode", then "TimeLimit.truncated" (the time
        # limit ended the episode, not a terminal state) and "terminal_observation", then the auto-reset.
        infos: list[dict[str, Any]] = [{} for _ in range(n)]
        ended = np.flatnonzero(dones)
        if self.monitor:
            elapsed = round(time.time() - self.t_start, 6)
            for k in ended:
                infos[k]["episode"] = {
                    "r": round(float(self._episode_returns[k]), 6),
                    "l": int(self._elapsed[k]),
                    "t": elapsed,
                }
        time_limited = dones & ~terminated
        for info, limited in zip(infos, time_limited, strict=True):
            info["TimeLimit.truncated"] = bool(limited)
        for k in ended:
            infos[k]["terminal_observation"] = observations[k].copy()
        restarts = self._draw_initial_states(ended.tolist())
        next_states[ended] = restarts
        observations[ended] = self._observations(restarts)
        self._elapsed[ended] = 0
        self._episode_returns[ended] = 0.0
        self._states = next_states
        return observations, rewards, dones, infos

    def _draw_initial_states(self, copies: list[int]) -> np.ndarray:
        assert self._generators is not None
        streams = CopyStreams([self._generators[k] for k in copies])
        return np.asarray(self._unwrapped.initial_states(len(copies), streams), dtype=np.float64).reshape(len(copies), -1)

    def _observations(self, states: np.ndarray) -> np.ndarray:
        """A fresh ``(n, *obs_shape)`` array in the observation dtype (the state buffer is never handed out)."""
        return states.astype(self._obs_dtype).reshape((states.shape[0], *self._obs_shape))

    def close(self) -> None:
        self.env.close()

    def get_images(self) -> Sequence[np.ndarray | None]:
        if self.render_mode != "rgb_array":
            return [None for _ in range(self.num_envs)]
        return self._frames(range(self.num_envs))

    def _frames(self, indices: Sequence[int] | range) -> list[np.ndarray | None]:
        if self.render_mode != "rgb_array":
            return [None for _ in indices]
        states = self._states if self._states is not None else np.zeros((self.num_envs, self._obs_dim))
        shape = self.observation_space.shape
        return [self._unwrapped._render_frame(states[k].reshape(shape)) for k in indices]

    # -- attributes and methods ---------------------------------------------------------------------------------

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        """
        :param attr_name: attribute name
        :param indices: copies (default all)
        :return: the attribute for each copy (the task's own for all but ``state`` and ``np_random``)
        """
        copies = list(self._get_indices(indices))
        if attr_name == "state":
            return [
                None if self._states is None else self._states[k].reshape(self.observation_space.shape).copy() for k in copies
            ]
        if attr_name == "np_random":
            return [None if self._generators is None else self._generators[k] for k in copies]
        value = self.env.get_wrapper_attr(attr_name)
        return [value for _ in copies]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        """
        Set a task attribute of every copy (the copies share their task).

        :param attr_name: attribute name
        :param value: new value
        :param indices: must be None or every copy
        """
        copies = sorted(set(self._get_indices(indices)))
        if copies != list(range(self.num_envs)):
            raise ValueError(
                f"set_attr({attr_name!r}) on copies {copies}: the copies of a MisTransferVecEnv share one task, "
                "so an attribute can only be set for all of them (indices=None); use one VecEnv per task"
            )
        if attr_name in _PER_COPY_ATTRIBUTES:
            raise ValueError(f"{attr_name} is per-copy state of the batch; use reset (with options) or seed instead")
        self.env.set_wrapper_attr(attr_name, value)

    def env_method(
        self, method_name: str, *method_args: Any, indices: VecEnvIndices = None, **method_kwargs: Any
    ) -> list[Any]:
        """
        Call a method of the task for each copy (``render`` renders each copy's state).

        :param method_name: method name
        :param method_args: positional arguments
        :param indices: copies (default all)
        :param method_kwargs: keyword arguments
        :return: one result per copy
        """
        copies = list(self._get_indices(indices))
        if method_name == "render":
            return self._frames(copies)
        if method_name in ("reset", "step"):
            raise ValueError(
                f"env_method({method_name!r}) would step the shared task, not a copy; call the VecEnv's {method_name}"
            )
        method = self.env.get_wrapper_attr(method_name)
        return [method(*method_args, **method_kwargs) for _ in copies]

    def env_is_wrapped(self, wrapper_class: type[gym.Wrapper], indices: VecEnvIndices = None) -> list[bool]:
        """
        :param wrapper_class: a gymnasium wrapper class
        :param indices: copies (default all)
        :return: whether each copy behaves as wrapped in it (``Monitor`` when ``monitor``, and ``gym.make``'s wrappers)
        """
        wrapped = is_wrapped(self.env, wrapper_class) or (self.monitor and issubclass(Monitor, wrapper_class))
        return [wrapped for _ in self._get_indices(indices)]

    def __repr__(self) -> str:
        return f"MisTransferVecEnv({self.env_id!r}, n_envs={self.num_envs}, task={self.task_kwargs!r})"


class _TaskGroup:
    """
    Tasks of one env that differ only in declared row parameters (``row_parameters`` of the env and of its
    transition model): one call of the vectorised pieces steps rows of all of them, with each row's task parameters.

    :param tasks: the unwrapped envs of the tasks
    :param counts: rows of each task, in order
    """

    def __init__(self, tasks: Sequence[MisTransferEnv], counts: Sequence[int]) -> None:
        first = tasks[0]
        self._env = first
        self._row_attributes: list[tuple[Any, str, np.ndarray]] = []
        if len(tasks) > 1:
            # private copies carry the per-row arrays; the tasks' own objects are never modified
            self._env = copy.copy(first)
            self._env.transition_model = copy.copy(first.transition_model)
            for target, sources, declared in (
                (self._env.transition_model, [t.transition_model for t in tasks], first.transition_model.row_parameters),
                (self._env, list(tasks), first.row_parameters),
            ):
                for attribute in declared.values():
                    values = np.stack([np.asarray(getattr(source, attribute), dtype=np.float64) for source in sources])
                    self._row_attributes.append((target, attribute, np.repeat(values, counts, axis=0)))

    @staticmethod
    def shared_parameters(task: MisTransferEnv) -> dict[str, Any]:
        """:return: the task parameters that must be equal for tasks to step in one call (all but the row ones)."""
        rows = {*task.transition_model.row_parameters, *task.row_parameters}
        return {key: value for key, value in task.task.items() if key not in rows}

    @staticmethod
    def partition(tasks: Sequence[MisTransferEnv]) -> list[list[int]]:
        """:return: the indices of the tasks, grouped by equal :meth:`shared_parameters` (first appearance order)."""
        groups: list[tuple[dict[str, Any], list[int]]] = []
        for k, task in enumerate(tasks):
            shared = _TaskGroup.shared_parameters(task)
            match = next((members for parameters, members in groups if parameters == shared), None)
            if match is None:
                groups.append((shared, [k]))
            else:
                match.append(k)
        return [members for _, members in groups]

    def step(self, rows: np.ndarray, states: np.ndarray, actions: np.ndarray, streams: CopyStreams) -> tuple[np.ndarray, ...]:
        """:func:`step_rows` of the group's rows ``rows`` (indices into the group's rows)."""
        for target, attribute, values in self._row_attributes:
            setattr(target, attribute, values[rows])
        return step_rows(self._env, states, actions, streams)


class FirstEpisodes:
    """
    The first episode of every copy of several tasks of one ``mistransfer/*`` env, simulated as one batch: what
    collecting a dataset needs, in one pass per time step whatever the number of tasks.

    The copies are rows, task by task (task ``k`` owns the rows ``rows[k]``). Copy ``i`` of task ``k`` draws from
    the generator ``np_random(copy_seeds(seeds[k], copies[k])[i])`` and steps with task ``k``'s own transition
    model, reward and termination (:func:`step_rows`), so until its episode ends it replays copy ``i`` of
    ``make_vec_env(env_id, copies[k], seeds[k], **tasks[k])``, and the single env reset with that seed, step for
    step: same observations (in the observation dtype), rewards, terminal states and time-limit truncations. A copy
    whose episode ended is not stepped again (no auto-reset). Tasks that differ only in the parameters the env
    declares as ``row_parameters`` (e.g. the cart-pole's mass and pole length) step in one call of the vectorised
    pieces, each row with its own task's values; other tasks step in one call per group of equal parameters.

    :param env_id: a registered ``mistransfer/*`` id
    :param tasks: ``gym.make`` keyword arguments of each task (``max_episode_steps`` allowed)
    :param copies: number of copies of each task
    :param seeds: seed of each task's copies (an integer, a ``SeedSequence`` or None for fresh entropy), as
        ``MisTransferVecEnv.seed`` takes it
    """

    def __init__(
        self,
        env_id: str,
        tasks: Sequence[Mapping[str, Any]],
        copies: Sequence[int],
        seeds: Sequence[int | np.random.SeedSequence | None],
    ) -> None:
        if len(tasks) == 0 or not len(tasks) == len(copies) == len(seeds):
            raise ValueError(f"tasks, copies and seeds need one entry per task, got {len(tasks)}, {len(copies)}, {len(seeds)}")
        counts = [int(n) for n in copies]
        if any(n < 1 for n in counts):
            raise ValueError(f"copies must be positive integers, got {list(copies)}")
        self.tasks: list[MisTransferEnv] = []
        limits, lows, highs = [], [], []
        for k, task in enumerate(tasks):
            env = gym.make(env_id, **dict(task))
            try:
                problem = batching_problem(env)
                if problem is not None:
                    raise ValueError(f"{env_id} has no batched version: {problem}")
                if k == 0:
                    self.observation_space, self.action_space = env.observation_space, env.action_space
                elif _layout(env) != (self.observation_space.shape, self.observation_space.dtype, self.action_space.shape):
                    raise ValueError(
                        f"tasks[{k}] of {env_id} has the spaces {env.observation_space} / {env.action_space} and tasks[0] "
                        f"{self.observation_space} / {self.action_space}: one batch needs the same shapes and dtype"
                    )
                self.tasks.append(env.unwrapped)  # type: ignore[arg-type]
                limit = _time_limit(env)
                limits.append(np.iinfo(np.int64).max if limit is None else limit)
                low, high = _action_bounds(env.action_space)
                lows.append(low)
                highs.append(high)
            finally:
                env.close()
        starts = np.cumsum([0, *counts])
        #: the rows of each task
        self.rows = [slice(int(a), int(b)) for a, b in itertools.pairwise(starts)]
        self.n = int(starts[-1])
        #: the action bounds of each row's task, ``(n, action_dim)`` (to clip actions as for the single env;
        #: ``±inf`` for a ``Discrete`` space)
        self.action_low, self.action_high = (np.repeat(np.stack(b), counts, axis=0) for b in (lows, highs))
        self._obs_dim = int(np.prod(self.observation_space.shape))  # type: ignore[arg-type]
        self._action_dim = int(np.prod(self.action_space.shape))  # type: ignore[arg-type]
        self._limits = np.repeat(np.asarray(limits, dtype=np.int64), counts)
        self._generators = [[np_random(s)[0] for s in copy_seeds(seed, n)] for seed, n in zip(seeds, counts, strict=True)]
        self._states = np.zeros((self.n, self._obs_dim))
        self._elapsed = np.zeros(self.n, dtype=np.int64)
        #: which copies are still in their first episode
        self.running = np.zeros(self.n, dtype=bool)
        self._started = False
        # (group, its rows, their generators): the tasks of a group step in one call
        self._groups = [
            (
                _TaskGroup([self.tasks[k] for k in group], [counts[k] for k in group]),
                np.concatenate([np.arange(self.rows[k].start, self.rows[k].stop) for k in group]),
                [generator for k in group for generator in self._generators[k]],
            )
            for group in _TaskGroup.partition(self.tasks)
        ]

    def reset(self) -> np.ndarray:
        """
        Draw every copy's initial state (once: each copy runs one episode).

        :return: ``(n, obs_dim)`` observations as the env returns them (in its dtype), as float64
        """
        if self._started:
            raise RuntimeError("FirstEpisodes runs one episode per copy: reset() is called once, before step()")
        self._started = True
        for task, rows, generators in zip(self.tasks, self.rows, self._generators, strict=True):
            states = task.initial_states(len(generators), CopyStreams(generators))
            self._states[rows] = np.asarray(states, dtype=np.float64).reshape(len(generators), -1)
        self.running[:] = True
        return self._observations(self._states)

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """
        Step the copies still running (the other rows of ``actions`` are ignored).

        :param actions: ``(n, *action_shape)`` actions, as the single env takes them (the dynamics clip them)
        :return: next observations ``(n, obs_dim)`` (in the observation dtype, as float64), rewards ``(n,)``,
            ``terminated`` (a terminal state) and ``truncated`` (the time limit, not a terminal state, ended the
            episode) ``(n,)``; set for the rows that were running, zero elsewhere. The copies whose episode ended
            are no longer :attr:`running`.
        """
        if not self._started:
            raise RuntimeError("call reset() before step()")
        flat = _flat_actions(actions, self.n, self._action_dim, self.action_space.shape)
        stepped = np.flatnonzero(self.running)
        rewards, terminated = np.zeros(self.n), np.zeros(self.n, dtype=bool)
        for group, rows, generators in self._groups:
            active = np.flatnonzero(self.running[rows])
            if active.size == 0:
                continue
            index = rows[active]
            streams = CopyStreams([generators[i] for i in active])
            self._states[index], rewards[index], terminated[index] = group.step(
                active, self._states[index], flat[index], streams
            )
        next_obs = np.zeros((self.n, self._obs_dim))
        next_obs[stepped] = self._observations(self._states[stepped])
        self._elapsed[stepped] += 1
        truncated = self.running & ~terminated & (self._elapsed >= self._limits)
        self.running &= ~(terminated | truncated)
        return next_obs, rewards, terminated, truncated

    def _observations(self, states: np.ndarray) -> np.ndarray:
        return states.astype(self.observation_space.dtype).astype(np.float64)


def make_vec_env(
    env_id: str,
    n_envs: int = 1,
    seed: int | np.random.SeedSequence | None = None,
    monitor: bool = True,
    **task: Any,
) -> MisTransferVecEnv:
    """
    A batched VecEnv of ``n_envs`` copies of the task ``gym.make(env_id, **task)``.

    :param env_id: a registered ``mistransfer/*`` id
    :param n_envs: number of copies
    :param seed: seed of the copies (used at the first reset): copy ``i`` is reset with
        ``copy_seeds(seed, n_envs)[i]``, the 128-bit integer of child ``i`` of ``SeedSequence(seed)``;
        None draws fresh entropy
    :param monitor: add ``Monitor`` statistics (``info["episode"]``) to finished episodes
    :param task: the task's ``gym.make`` keyword arguments (``max_episode_steps`` and ``render_mode`` allowed)
    :return: the VecEnv
    """
    venv = MisTransferVecEnv(env_id, n_envs, task, monitor=monitor)
    if seed is not None:
        venv.seed(seed)
    return venv
