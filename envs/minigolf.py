"""One-dimensional minigolf (paper Section 6.3 and Appendix D.3), in metres.

The ball lies at distance ``x ∈ [0, 20]`` from the hole. A putt of strength ``ā = clip(a, 1e-5, 5)`` gives the ball
speed ``u = ā l (1 + ε)``, ``ε ~ N(0, sigma²)`` truncated to ``|ε| <= 1``; with deceleration ``d = (5/7) rho g`` it rolls
``u² / (2 d)``: ``x' = x - u² / (2 d)``. Outcome (function of ``x'`` and the task's hole size ``D`` and friction
``rho`` only): ``x' > 0`` short, reward -1, continue; ``-(2D - r_b)² g / (4 r_b d) <= x' <= 0`` holed, reward 0,
terminated; otherwise overshot and lost, reward -100, terminated. ``x' < 0`` is the (virtual) position past
the hole, so the observation space extends below 0, down to the fixed ``MIN_POSITION = -1000`` m. The bound is
the same for every task (sources and target must share one observation space); a task whose strongest shot
(``ā = 5``, ``ε = 1`` from ``x = 0``) could roll further is rejected.
"""

import math
from collections.abc import Mapping
from typing import Any, ClassVar

import numpy as np
from gymnasium import spaces
from scipy.special import erf, ndtr, ndtri

from envs.common import (
    BLACK,
    MisTransferEnv,
    TransitionModel,
    as_batch,
    canvas,
    check_scalar,
    deterministic_density_error,
    fill_disc,
    fill_rect,
    to_pixel,
)
from envs.streams import RandomSource

GRAVITY = 9.81
BALL_RADIUS = 0.02135
MIN_ACTION, MAX_ACTION = 1e-5, 5.0
MAX_DISTANCE = 20.0
#: lower bound of the observation space (virtual position past the hole), shared by every task
MIN_POSITION = -1000.0
_LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)
# Round-off allowed at the far end of the support (Δ = 4k, i.e. ε = +1).
_SUPPORT_RTOL = 1e-9


class MinigolfModel(TransitionModel):
    """
    Exact transition model of :class:`MinigolfEnv` (dynamics parameters only; the hole size is a reward parameter).

    With ``k = ā² l² / (2d)``, ``Δ = x - x'`` and ``ε = sqrt(Δ/k) - 1``, the density is
    ``p(x' | x, a) = φ(ε/sigma) / (sigma Z 2k (1 + ε))`` for ``0 < Δ <= 4k`` and 0 otherwise, ``Z = 2Φ(1/sigma) - 1``.

    :param putter_length: putter length ``l`` (> 0)
    :param friction: rolling friction ``rho`` (> 0)
    :param noise_std: std ``sigma`` of the (truncated) relative speed noise (>= 0)
    """

    row_parameters: ClassVar[Mapping[str, str]] = {"putter_length": "putter_length", "friction": "friction"}

    def __init__(self, putter_length: float = 1.0, friction: float = 0.131, noise_std: float = 0.3) -> None:
        super().__init__(obs_dim=1, act_dim=1)
        self.putter_length = check_scalar("putter_length", putter_length, positive=True)
        self.friction = check_scalar("friction", friction, positive=True)
        self.noise_std = check_scalar("noise_std", noise_std, nonnegative=True)

    def params(self) -> dict[str, Any]:
        return {"putter_length": self.putter_length, "friction": self.friction, "noise_std": self.noise_std}

    @property
    def deceleration(self) -> float:
        """``d = (5/7) rho g`` (rolling ball)."""
        return 5.0 / 7.0 * self.friction * GRAVITY

    @property
    def min_next_position(self) -> float:
        """Smallest reachable ``x'``: from ``x = 0`` with ``ā = 5`` and ``ε = 1``."""
        return -((2.0 * MAX_ACTION * self.putter_length) ** 2) / (2.0 * self.deceleration)

    def _roll_scale(self, actions: np.ndarray) -> np.ndarray:
        """``k = ā² l² / (2d)``, the roll distance of a noiseless putt."""
        a_bar = np.clip(actions[:, 0], MIN_ACTION, MAX_ACTION)
        return (a_bar * self.putter_length) ** 2 / (2.0 * self.deceleration)

    def log_prob(self, obs: np.ndarray, actions: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        if self.noise_std == 0.0:
            raise deterministic_density_error("This minigolf task")
        s, a, s2 = self._check(obs, actions, next_obs)
        assert s2 is not None
        k = self._roll_scale(a)
        delta = s[:, 0] - s2[:, 0]
        # x - x' is known only to a few ulps of x: a tiny roll (small k, or eps near -1) can round to 0, and a roll at
        # eps = +1 can round past 4k; both are inside the support, evaluated at the nearest resolvable roll.
        slack = 4.0 * np.spacing(np.maximum(np.abs(s[:, 0]), np.abs(s2[:, 0])))
        inside = (delta > -slack) & (delta <= 4.0 * k * (1.0 + _SUPPORT_RTOL) + slack)
        rolled = np.clip(delta, np.minimum(slack, 4.0 * k), 4.0 * k)
        one_plus_eps = np.sqrt(np.clip(np.where(inside, rolled / k, 1.0), 0.0, 4.0))
        eps = one_plus_eps - 1.0
        sd = self.noise_std
        log_z = math.log(erf(1.0 / (sd * math.sqrt(2.0))))  # Z = P(|N(0, sigma²)| <= 1)
        logp = -0.5 * (eps / sd) ** 2 - _LOG_SQRT_2PI - math.log(sd) - log_z - np.log(2.0 * k * one_plus_eps)
        return np.where(inside, logp, -np.inf)

    def truncated_noise_variance(self) -> float:
        """:return: ``Var[ε]`` of ``N(0, sigma²)`` truncated to ``[-1, 1]``."""
        sd = self.noise_std
        if sd == 0.0:
            return 0.0
        b = 1.0 / sd
        z = 2.0 * float(ndtr(b)) - 1.0
        return sd**2 * (1.0 - 2.0 * b * math.exp(-0.5 * b * b - _LOG_SQRT_2PI) / z)

    def mean(self, obs: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """``E[x'] = x - k E[(1 + ε)²] = x - k (1 + Var[ε])`` (ε is symmetric)."""
        s, a, _ = self._check(obs, actions)
        return s - (self._roll_scale(a) * (1.0 + self.truncated_noise_variance()))[:, None]

    def sample_noise(self, n: int, rng: RandomSource) -> np.ndarray:
        """
        Exact draws of ``ε ~ N(0, sigma²)`` truncated to ``[-1, 1]`` by inverting the CDF.

        :param n: number of draws
        :param rng: random generator
        :return: ``(n,)``
        """
        u = rng.random(n)
        if self.noise_std == 0.0:
            return np.zeros(n)
        lo = float(ndtr(-1.0 / self.noise_std))
        # Invert in the lower half only (symmetry), where ndtri is accurate.
        half = np.abs(u - 0.5)
        eps = -self.noise_std * ndtri(lo + (0.5 - half) * (1.0 - 2.0 * lo))
        return np.clip(np.where(u >= 0.5, eps, -eps), -1.0, 1.0)

    def sample(self, obs: np.ndarray, actions: np.ndarray, rng: RandomSource) -> np.ndarray:
        s, a, _ = self._check(obs, actions)
        eps = self.sample_noise(s.shape[0], rng)
        return s - (self._roll_scale(a) * (1.0 + eps) ** 2)[:, None]


class MinigolfEnv(MisTransferEnv):
    """
    Minigolf putting task (see the module docstring). ``gamma = 1.0``; registered with ``max_episode_steps=20``.

    :param putter_length: putter length ``l`` (> 0; paper range [0.7, 1.0], target 1.0)
    :param friction: rolling friction ``rho`` (> 0; paper range [0.065, 0.196], target 0.131). Together
        ``putter_length² / friction <= 140`` is required, so that the strongest shot ends inside the shared
        observation box ``[MIN_POSITION, 20] = [-1000, 20]`` (the paper's ranges need at most 15.4)
    :param hole_size: hole size ``D`` (paper range [0.10, 0.15], target 0.10); must exceed the ball diameter
        ``2 r_b = 0.0427`` so the ball fits
    :param noise_std: std of the relative speed noise (>= 0; 0 is deterministic and has no density)
    :param render_mode: ``None`` or ``"rgb_array"``
    """

    metadata: dict[str, Any] = {"render_modes": ["rgb_array"], "render_fps": 4}  # noqa: RUF012
    gamma = 1.0
    default_horizon = 20
    #: noise family for estimated models of this env: ``sqrt(x - x')`` is its mean times ``1 + eps`` (not additive
    #: Gaussian noise on ``x'``); ``sb3_mistransfer`` estimators read it to pick their likelihood
    transition_noise = "minigolf"
    #: features of a linear policy of this env when the user chooses none: ``[1, s/20, (s/20)^2, (s/20)^3]``, those of
    #: the authors' code (the paper's text says ``[1, s, ..., s^4]``); without a constant feature a linear policy
    #: from ``theta = 0`` never putts far enough to hole the ball, so it never sees a better return than -20
    policy_features: dict[str, Any] = {"features": "polynomial", "degree": 3, "scale": 20.0, "bias": True}  # noqa: RUF012
    row_parameters: ClassVar[Mapping[str, str]] = {"hole_size": "hole_size"}
    transition_model: MinigolfModel

    def __init__(
        self,
        putter_length: float = 1.0,
        friction: float = 0.131,
        hole_size: float = 0.10,
        noise_std: float = 0.3,
        render_mode: str | None = None,
    ) -> None:
        super().__init__(render_mode)
        self.transition_model = MinigolfModel(putter_length, friction, noise_std)
        self.hole_size = check_scalar("hole_size", hole_size, positive=True)
        if self.hole_size <= 2.0 * BALL_RADIUS:
            raise ValueError(f"hole_size must exceed the ball diameter {2.0 * BALL_RADIUS}, got {self.hole_size}")
        if self.transition_model.min_next_position < MIN_POSITION:
            raise ValueError(
                f"putter_length={self.transition_model.putter_length} with friction={self.transition_model.friction} lets "
                f"the ball roll to x' = {self.transition_model.min_next_position:.1f}, below the observation bound "
                f"{MIN_POSITION}; need putter_length**2 / friction <= "
                f"{-MIN_POSITION * 2.0 * 5.0 / 7.0 * GRAVITY / (2.0 * MAX_ACTION) ** 2:.1f}"
            )
        # One box for every task, so sources and target share their observation space.
        self.observation_space = spaces.Box(MIN_POSITION, MAX_DISTANCE, shape=(1,), dtype=np.float64)
        self.action_space = spaces.Box(MIN_ACTION, MAX_ACTION, shape=(1,), dtype=np.float32)
        self._task = {**self.transition_model.params(), "hole_size": self.hole_size}

    @property
    def holed_threshold(self) -> float:
        """``x'`` at or above this value (and <= 0) is holed: ``-(2D - r_b)² g / (4 r_b d)``."""
        d = self.transition_model.deceleration
        return -((2.0 * self.hole_size - BALL_RADIUS) ** 2) * GRAVITY / (4.0 * BALL_RADIUS * d)

    def reward_fn(self, obs: np.ndarray, actions: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        """Reward of ``(x, x')`` with this task's ``(D, rho)``: -1 short, 0 holed, -100 lost."""
        _, _, s2 = self.transition_model._check(obs, actions, next_obs)
        assert s2 is not None
        x2 = s2[:, 0]
        return np.where(x2 > 0.0, -1.0, np.where(x2 >= self.holed_threshold, 0.0, -100.0))

    def is_terminal(self, next_obs: np.ndarray) -> np.ndarray:
        return as_batch("next_obs", next_obs, 1)[:, 0] <= 0.0

    def initial_states(self, n: int, rng: RandomSource) -> np.ndarray:
        return rng.uniform(0.0, MAX_DISTANCE, size=(n, 1))

    def _render_frame(self, state: np.ndarray) -> np.ndarray:
        # Schematic: green, hole at x = 0 near the left edge, ball at x (past-the-hole positions pinned left).
        img = canvas(100, 400, (60, 160, 60))
        low, high = -1.0, MAX_DISTANCE
        hole_col = to_pixel(0.0, low, high, 400)
        fill_rect(img, 45, 55, hole_col - 3, hole_col + 3, BLACK)
        fill_disc(img, 50, to_pixel(float(state[0]), low, high, 400), 4, (255, 255, 255))
        return img
