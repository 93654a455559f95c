"""Shared pieces of the ``mistransfer/*`` environments.

- validation helpers that turn bad task parameters into ``ValueError`` naming the parameter,
- :class:`TransitionModel`, the base class of the exact, vectorised, picklable transition models,
- :class:`MisTransferEnv`, the gymnasium base class whose ``step`` samples from its own transition model
  (so ``step`` and ``transition_model.sample`` can never diverge, and the batched envs of :mod:`envs.vec_env`
  reuse exactly these pieces),
- tiny numpy drawing helpers for the schematic ``rgb_array`` renderings.
"""

import abc
import copy
import math
from collections.abc import Mapping
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from envs.streams import RandomSource

# --------------------------------------------------------------------------------------------------------------
# Validation
# --------------------------------------------------------------------------------------------------------------


def check_scalar(name: str, value: Any, *, positive: bool = False, nonnegative: bool = False) -> float:
    """
    Convert a task parameter to a finite Python float.

    :param name: parameter name, used in the error message
    :param value: the value to check (anything ``float()`` accepts, incl. 0-d / size-1 arrays)
    :param positive: require ``value > 0``
    :param nonnegative: require ``value >= 0``
    :return: the value as a Python float
    """
    try:
        arr = np.asarray(value, dtype=np.float64)
        if arr.size != 1:
            raise ValueError
        out = float(arr.reshape(()))
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a real number, got {value!r}") from None
    if not math.isfinite(out):
        raise ValueError(f"{name} must be finite, got {out}")
    if positive and out <= 0.0:
        raise ValueError(f"{name} must be > 0, got {out}")
    if nonnegative and out < 0.0:
        raise ValueError(f"{name} must be >= 0, got {out}")
    return out


def check_matrix(name: str, value: Any, shape: tuple[int | None, int | None]) -> np.ndarray:
    """
    Convert a task parameter to a finite 2-D float64 array of the expected shape.

    :param name: parameter name, used in the error message
    :param value: nested lists or an array
    :param shape: expected ``(rows, cols)``; ``None`` leaves a dimension free
    :return: a fresh float64 array
    """
    try:
        arr = np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a numeric matrix, got {value!r}") from None
    if arr.ndim != 2 or arr.size == 0:
        raise ValueError(f"{name} must be a non-empty 2-D matrix, got shape {arr.shape}")
    for got, want in zip(arr.shape, shape, strict=True):
        if want is not None and got != want:
            raise ValueError(f"{name} must have shape {tuple(s if s is not None else '*' for s in shape)}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite")
    return arr


def as_batch(name: str, value: Any, dim: int, n: int | None = None) -> np.ndarray:
    """
    View a batch argument of a transition model as a float64 array of shape ``(N, dim)``.

    :param name: argument name for error messages
    :param value: array-like of shape ``(N, dim)``
    :param dim: expected trailing dimension
    :param n: expected batch size (``None``: any)
    :return: float64 array (a view when no conversion is needed)
    """
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != dim or (n is not None and arr.shape[0] != n):
        want = f"({n if n is not None else 'N'}, {dim})"
        raise ValueError(f"{name} must have shape {want}, got {arr.shape}")
    return arr


# --------------------------------------------------------------------------------------------------------------
# Transition models
# --------------------------------------------------------------------------------------------------------------


class TransitionModel(abc.ABC):
    """
    Exact transition kernel ``P(s' | s, a)`` of one task, vectorised over a batch of transitions.

    Models hold only their (dynamics) task parameters as plain attributes, never a reference to an env,
    so they pickle and copy cheaply. ``actions`` are always the **unclipped** actions; the model clips them
    as the env does.

    :param obs_dim: observation dimension
    :param act_dim: action dimension
    """

    #: task parameters (``task`` key -> attribute) that :meth:`sample` also takes as an array with one value per
    #: batch row (shape ``(N, *shape of the parameter)``), so that one call steps rows of several tasks that differ
    #: only in these (:class:`envs.vec_env.FirstEpisodes`); the arithmetic of ``sample`` must broadcast them row-wise
    row_parameters: ClassVar[Mapping[str, str]] = {}

    def __init__(self, obs_dim: int, act_dim: int) -> None:
        self.obs_dim = obs_dim
        self.act_dim = act_dim

    @property
    def deterministic(self) -> bool:
        """
        Whether the next state is a function of ``(s, a)`` (a task with ``noise_std=0``): ``log_prob`` is then
        undefined and :meth:`mean` is the next state (learners weight such transitions with a pseudo-likelihood).
        """
        return getattr(self, "noise_std", None) == 0.0

    def _check(self, obs: Any, actions: Any, next_obs: Any = None) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        s = as_batch("obs", obs, self.obs_dim)
        a = as_batch("actions", actions, self.act_dim, s.shape[0])
        s2 = None if next_obs is None else as_batch("next_obs", next_obs, self.obs_dim, s.shape[0])
        return s, a, s2

    @abc.abstractmethod
    def log_prob(self, obs: np.ndarray, actions: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        """
        Log-density of the observed next observations.

        :param obs: ``(N, obs_dim)`` states
        :param actions: ``(N, act_dim)`` unclipped actions
        :param next_obs: ``(N, obs_dim)`` next states
        :return: ``(N,)`` log-densities, ``-inf`` outside the support
        """

    @abc.abstractmethod
    def mean(self, obs: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """
        Conditional mean ``E[s' | s, a]``.

        :param obs: ``(N, obs_dim)`` states
        :param actions: ``(N, act_dim)`` unclipped actions
        :return: ``(N, obs_dim)``
        """

    @abc.abstractmethod
    def sample(self, obs: np.ndarray, actions: np.ndarray, rng: RandomSource) -> np.ndarray:
        """
        Draw next states; ``env.step`` and the batched envs use exactly this method.

        Row ``k`` of every draw must be taken from row ``k`` of ``rng`` in order (``rng.standard_normal((N, ...))``,
        ``rng.random(N)``, ...), so that a :class:`~envs.streams.CopyStreams` gives each row its own stream.

        :param obs: ``(N, obs_dim)`` states
        :param actions: ``(N, act_dim)`` unclipped actions
        :param rng: numpy random generator, or one generator per row
        :return: ``(N, obs_dim)``
        """

    def params(self) -> dict[str, Any]:
        """:return: the model's task parameters (the constructor kwargs)."""
        return {}

    def __repr__(self) -> str:
        args = ", ".join(f"{k}={v!r}" for k, v in self.params().items())
        return f"{type(self).__name__}({args})"


def deterministic_density_error(what: str) -> ValueError:
    """
    :param what: description of the task
    :return: the error raised by ``log_prob`` of a noiseless task
    """
    return ValueError(
        f"{what} is deterministic (noise_std=0): a Dirac transition has no density, so log_prob is undefined. "
        "Use noise_std > 0 (or, for the continuous cart-pole, pseudo_likelihood_std)."
    )


# --------------------------------------------------------------------------------------------------------------
# Environment base class
# --------------------------------------------------------------------------------------------------------------


class MisTransferEnv(gym.Env[np.ndarray, np.ndarray]):
    """
    Base class of the ``mistransfer/*`` envs.

    Subclasses set ``observation_space``, ``action_space``, ``transition_model`` and ``_task`` in ``__init__``
    and implement :meth:`reward_fn`, :meth:`is_terminal`, :meth:`initial_states` and :meth:`_render_frame`.
    ``step`` draws ``s'`` from ``transition_model.sample`` with ``self.np_random``, scores it with
    ``reward_fn`` and terminates with ``is_terminal``; truncation is left to the registered ``TimeLimit``.

    :param render_mode: ``None`` or ``"rgb_array"`` (a schematic numpy drawing)
    """

    metadata: dict[str, Any] = {"render_modes": ["rgb_array"], "render_fps": 30}  # noqa: RUF012
    #: documented default discount of the task family (not a task parameter: it never changes the dynamics)
    gamma: float = 0.99
    #: horizon used by the closed forms when the env was not made through the registry
    default_horizon: int = 20
    #: noise family that estimated models of this env should use (``None``: additive Gaussian)
    transition_noise: str | None = None
    #: the env's own task parameters (``task`` key -> attribute) that :meth:`reward_fn` and :meth:`is_terminal` also
    #: take as arrays with one value per batch row (see ``TransitionModel.row_parameters``)
    row_parameters: ClassVar[Mapping[str, str]] = {}

    observation_space: spaces.Box
    action_space: spaces.Box
    transition_model: TransitionModel

    def __init__(self, render_mode: str | None = None) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or one of {self.metadata['render_modes']}, got {render_mode!r}")
        self.render_mode = render_mode
        self._task: dict[str, Any] = {}
        self._state: np.ndarray | None = None

    @property
    def task(self) -> dict[str, Any]:
        """All task parameters (JSON-able), such that ``gym.make(id, **env.unwrapped.task)`` rebuilds this task."""
        return copy.deepcopy(self._task)

    @property
    def stochastic_coordinates(self) -> tuple[int, ...] | None:
        """
        Observation indices that carry the transition noise (``None``: all). The other coordinates must be a
        deterministic function, identical in every task, of the state and these coordinates: they then cancel in
        every density ratio, and ``transition_model.log_prob`` is the density of these coordinates only.
        """
        return None

    @property
    def state(self) -> np.ndarray | None:
        """A copy of the current state (``None`` before the first reset)."""
        return None if self._state is None else self._state.copy()

    @property
    def horizon(self) -> int:
        """
        Horizon used when ``horizon=None``: the registered ``max_episode_steps``.

        ``gym.make`` hands the unwrapped env a spec without ``max_episode_steps``, so the registry entry is
        read; an override given to ``gym.make(..., max_episode_steps=H)`` is invisible here (pass it explicitly).
        """
        if self.spec is not None:
            if self.spec.max_episode_steps is not None:
                return int(self.spec.max_episode_steps)
            registered = gym.registry.get(self.spec.id)
            if registered is not None and registered.max_episode_steps is not None:
                return int(registered.max_episode_steps)
        return self.default_horizon

    # -- task-specific pieces ------------------------------------------------------------------------------------
    @abc.abstractmethod
    def reward_fn(self, obs: np.ndarray, actions: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        """
        This task's reward, exactly as ``step`` returns it (vectorised; actions unclipped).

        :param obs: ``(N, obs_dim)``
        :param actions: ``(N, act_dim)`` unclipped actions
        :param next_obs: ``(N, obs_dim)``
        :return: ``(N,)`` float64 rewards
        """

    @abc.abstractmethod
    def is_terminal(self, next_obs: np.ndarray) -> np.ndarray:
        """
        Whether reaching ``next_obs`` terminates the episode.

        :param next_obs: ``(N, obs_dim)``
        :return: ``(N,)`` bool
        """

    @abc.abstractmethod
    def initial_states(self, n: int, rng: RandomSource) -> np.ndarray:
        """
        Draw initial states (vectorised; ``reset`` draws one row with ``self.np_random``).

        :param n: number of states
        :param rng: numpy random generator, or one generator per row (row ``k`` drawn from row ``k`` only)
        :return: ``(n, obs_dim)`` float64
        """

    def _initial_state(self) -> np.ndarray:
        """:return: a float64 initial state drawn with ``self.np_random``."""
        return self.initial_states(1, self.np_random)[0]

    def check_initial_state(self, value: Any) -> np.ndarray:
        """
        :param value: a start state given as ``options["initial_state"]``
        :return: it as a float64 array of the observation shape
        :raises ValueError: if it is outside the observation space
        """
        state = np.array(value, dtype=np.float64).reshape(self.observation_space.shape)
        if not self.observation_space.contains(state):
            raise ValueError(f"options['initial_state'] {state} is outside the observation space")
        return state

    @abc.abstractmethod
    def _render_frame(self, state: np.ndarray) -> np.ndarray:
        """
        :param state: current state
        :return: ``(H, W, 3)`` uint8 image
        """

    # -- gymnasium API -------------------------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        """
        Start an episode.

        :param seed: seeds ``self.np_random`` (the only source of randomness)
        :param options: optional ``{"initial_state": array}`` to start from a given state inside the observation space
        :return: ``(obs, info)``
        """
        super().reset(seed=seed)
        if options is not None and options.get("initial_state") is not None:
            state = self.check_initial_state(options["initial_state"])
        else:
            state = self._initial_state()
        self._state = state
        return state.copy(), {}

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """
        One transition. The action is clipped by the dynamics (SB3's clipping is not relied upon).

        :param action: array of shape ``action_space.shape`` (float32 or float64); for a ``Discrete`` space an
            action index (a Python or numpy integer, or a one-element array), which the model validates
        :return: ``(obs, reward, terminated, truncated, info)``
        """
        if self._state is None:
            raise RuntimeError("Call reset() before step()")
        act = np.asarray(action, dtype=np.float64)
        if act.size != int(np.prod(self.action_space.shape)):
            raise ValueError(f"action must have shape {self.action_space.shape}, got {act.shape}")
        act = act.reshape(1, -1)
        if not np.all(np.isfinite(act)):
            raise ValueError(f"action must be finite, got {action}")
        s = self._state[None]
        s_next = self.transition_model.sample(s, act, self.np_random)
        reward = float(self.reward_fn(s, act, s_next)[0])
        terminated = bool(self.is_terminal(s_next)[0])
        self._state = s_next[0].copy()
        return s_next[0].copy(), reward, terminated, False, {}

    def render(self) -> np.ndarray | None:
        """:return: a schematic ``(H, W, 3)`` uint8 image for ``render_mode="rgb_array"``, else ``None``."""
        if self.render_mode is None:
            return None
        state = self._state if self._state is not None else np.zeros(self.observation_space.shape)
        return self._render_frame(state)


# --------------------------------------------------------------------------------------------------------------
# Schematic numpy rendering
# --------------------------------------------------------------------------------------------------------------

WHITE = (255, 255, 255)
BLACK = (0, 0, 0)


def canvas(height: int = 100, width: int = 400, color: tuple[int, int, int] = WHITE) -> np.ndarray:
    """
    :param height: image height in pixels
    :param width: image width in pixels
    :param color: background colour
    :return: ``(height, width, 3)`` uint8 image
    """
    img = np.empty((height, width, 3), dtype=np.uint8)
    img[:] = color
    return img


def to_pixel(value: float, low: float, high: float, size: int) -> int:
    """
    Map a coordinate in ``[low, high]`` to a pixel index in ``[0, size - 1]`` (clamped).

    :param value: coordinate
    :param low: coordinate of pixel 0
    :param high: coordinate of pixel ``size - 1``
    :param size: number of pixels
    :return: pixel index
    """
    frac = (value - low) / (high - low) if high > low else 0.5
    return int(np.clip(round(frac * (size - 1)), 0, size - 1))


def fill_rect(img: np.ndarray, top: int, bottom: int, left: int, right: int, color: tuple[int, int, int]) -> None:
    """
    Fill the pixel rectangle ``[top, bottom] x [left, right]`` (inclusive, clamped to the image).

    :param img: image to draw on (modified in place)
    :param top: first row
    :param bottom: last row
    :param left: first column
    :param right: last column
    :param color: RGB colour
    """
    h, w = img.shape[:2]
    r0, r1 = max(min(top, bottom), 0), min(max(top, bottom), h - 1)
    c0, c1 = max(min(left, right), 0), min(max(left, right), w - 1)
    if r0 <= r1 and c0 <= c1:
        img[r0 : r1 + 1, c0 : c1 + 1] = color


def fill_disc(img: np.ndarray, row: float, col: float, radius: float, color: tuple[int, int, int]) -> None:
    """
    Fill a disc (in place).

    :param img: image to draw on
    :param row: centre row
    :param col: centre column
    :param radius: radius in pixels
    :param color: RGB colour
    """
    rr, cc = np.ogrid[: img.shape[0], : img.shape[1]]
    img[(rr - row) ** 2 + (cc - col) ** 2 <= radius**2] = color


def draw_segment(
    img: np.ndarray, start: tuple[float, float], end: tuple[float, float], color: tuple[int, int, int], half_width: float = 1.0
) -> None:
    """
    Draw a thick segment between two ``(row, col)`` points (in place).

    :param img: image to draw on
    :param start: ``(row, col)`` of one end
    :param end: ``(row, col)`` of the other end
    :param color: RGB colour
    :param half_width: half thickness in pixels
    """
    rr, cc = np.ogrid[: img.shape[0], : img.shape[1]]
    (r0, c0), (r1, c1) = start, end
    dr, dc = r1 - r0, c1 - c0
    length2 = dr * dr + dc * dc
    # Projection of every pixel on the segment, clamped to its ends.
    t = np.clip(((rr - r0) * dr + (cc - c0) * dc) / length2, 0.0, 1.0) if length2 > 0 else np.zeros((1, 1))
    dist2 = (rr - (r0 + t * dr)) ** 2 + (cc - (c0 + t * dc)) ** 2
    img[dist2 <= half_width**2] = color
