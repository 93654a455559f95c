"""Continuous-action cart-pole (paper Section 6.2 and Appendix D.2).

Sutton-Barto cart-pole integrated with an explicit Euler step (positions move with the *old* velocities),
force ``30 * clip(a, ±1)``, reward 1 on every step including the failing one, termination when
``|x| > 2.4`` or ``|ϑ| > 12°``. Observation ``[x, ẋ, ϑ, ϑ̇]``.

Stochasticity, so that an exact transition density exists: Gaussian noise of std ``noise_std`` is added to the
two velocity components only. The positions are a deterministic function of the previous state
(``x' = x + τ ẋ``, ``ϑ' = ϑ + τ ϑ̇``), identical in every task, so in a likelihood ratio they cancel; ``log_prob``
therefore returns the Gaussian log-density of the two velocities and ``-inf`` when an observed position is not
the deterministic one (tolerance ``1e-6 (1 + |value|)``: far below the ``τ |ẋ|`` a position moves per step, yet
above the round-off of observations that went through float32 storage).

The authors' research code instead steps deterministically and weights with a Gaussian pseudo-likelihood
over all four components, ``N(s'; f(s, a), 0.09 I)``: ``pseudo_likelihood_std=0.3`` reproduces this (``noise_std``
then defaults to, and must be, 0). That ``log_prob`` is *not* the density of the env's transitions (these are
Dirac), so the resulting importance weights are a heuristic kept only for comparison with the paper.

Discrete actions (:class:`DiscreteCartPoleEnv`, ``mistransfer/DiscreteCartPole-v0``): the same noisy dynamics,
reward, termination, initial states, horizon and discount with ``Discrete(2)`` actions, a bang-bang force ``-F``
(action 0) or ``+F`` (action 1). Its model maps the action index to the force and steps with the very
:meth:`CartPoleModel.deterministic_next`; its density is the continuous one. ``F = 10``, gym's CartPole force
(the noiseless step is then gymnasium's ``CartPoleEnv`` step), rather than the continuous env's 30: a
bang-bang policy always pushes at full force, so the force sets how far apart the velocity updates of two tasks
are. Measured (first episodes of 1000 copies of the target task, undiscounted return = episode length):

==========================  ============  ============
policy                      F = 10        F = 30
==========================  ============  ============
``a = 0`` (θ = 0)           9.4           5.9
coin flip                   22.1          12.5
``1[ϑ + ϑ̇ > 0]``            187.1         189.6
``1[θ·s > 0]``              200.0         200.0
==========================  ============  ============

with ``θ = (0.1, 0.5, 3, 1)``. Both forces are learnable by a linear policy in 300 episodes (GPOMDP with a logistic
policy from θ = 0, batches of 10, Adam step 0.3, six seeds: mean length 186 at F = 10, 189 at F = 30). What
decides is transfer: on target data under ``1[θ·s > 0]`` the mean exact log-ratio per step between the target and
the source ``(masscart, length) = (0.9, 0.4)`` is -2.6 nats at F = 10 and -24 at F = 30 (it grows as F²; the
continuous env under a linear-Gaussian policy: about -6), so at F = 30 a source trajectory's density ratio is
negligible after a step or two, and at F = 10 its weights stay informative over several steps.
"""

import math
from collections.abc import Mapping
from typing import Any, ClassVar

import numpy as np
from gymnasium import spaces

from envs.common import (
    BLACK,
    MisTransferEnv,
    TransitionModel,
    as_batch,
    canvas,
    check_scalar,
    deterministic_density_error,
    draw_segment,
    fill_disc,
    fill_rect,
    to_pixel,
)
from envs.streams import RandomSource

_LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)
# Positions are deterministic; the tolerance only absorbs round-off (float32 storage: ~1e-7 relative).
_POSITION_RTOL = 1e-6
X_THRESHOLD = 2.4
THETA_THRESHOLD = 12.0 * 2.0 * math.pi / 360.0
#: nominal velocity bound of the observation space (the Gaussian noise is unbounded in principle; reaching it
#: would take thousands of standard deviations)
VELOCITY_BOUND = 1000.0


class CartPoleModel(TransitionModel):
    """
    Transition model of :class:`ContinuousCartPoleEnv`.

    :param masscart: cart mass (> 0)
    :param length: pole half-length (> 0), as in gym's CartPole
    :param noise_std: std of the Gaussian noise on the two velocity components (>= 0)
    :param pseudo_likelihood_std: if set (> 0), the dynamics are deterministic (``noise_std`` must be 0) and
        ``log_prob`` is the pseudo-likelihood ``N(s'; f(s, a), pseudo_likelihood_std² I)`` over all 4 components
    """

    gravity = 9.8
    masspole = 0.1
    force_mag = 30.0
    tau = 0.02
    row_parameters: ClassVar[Mapping[str, str]] = {"masscart": "masscart", "length": "length"}

    def __init__(
        self, masscart: float = 1.0, length: float = 0.5, noise_std: float = 0.05, pseudo_likelihood_std: float | None = None
    ) -> None:
        super().__init__(obs_dim=4, act_dim=1)
        self.masscart = check_scalar("masscart", masscart, positive=True)
        self.length = check_scalar("length", length, positive=True)
        self.noise_std = check_scalar("noise_std", noise_std, nonnegative=True)
        self.pseudo_likelihood_std = (
            None
            if pseudo_likelihood_std is None
            else check_scalar("pseudo_likelihood_std", pseudo_likelihood_std, positive=True)
        )
        if self.pseudo_likelihood_std is not None and self.noise_std != 0.0:
            raise ValueError(
                "noise_std must be 0 when pseudo_likelihood_std is set (the pseudo-likelihood option steps deterministically)"
            )

    @property
    def deterministic(self) -> bool:
        """Noise-free steps without the pseudo-likelihood option: no density (``log_prob`` raises)."""
        return self.noise_std == 0.0 and self.pseudo_likelihood_std is None

    @property
    def stochastic_coordinates(self) -> tuple[int, ...]:
        """
        Observation indices that carry the transition noise: the two velocities. The positions are a deterministic
        function of the previous state, identical in every task, so ``log_prob`` leaves them out (they cancel in
        every density ratio); estimated models of this family model the velocities only. The pseudo-likelihood
        option weights all four components.
        """
        return (0, 1, 2, 3) if self.pseudo_likelihood_std is not None else (1, 3)

    def params(self) -> dict[str, Any]:
        return {
            "masscart": self.masscart,
            "length": self.length,
            "noise_std": self.noise_std,
            "pseudo_likelihood_std": self.pseudo_likelihood_std,
        }

    def _forces(self, actions: np.ndarray) -> np.ndarray:
        """
        The force on the cart of each action (the one piece the discrete cart-pole changes).

        :param actions: ``(N, 1)`` checked actions
        :return: ``(N,)`` forces ``force_mag * clip(a, -1, 1)``
        """
        return self.force_mag * np.clip(actions[:, 0], -1.0, 1.0)

    def deterministic_next(self, obs: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """
        Noise-free Euler step ``f(s, a)``.

        :param obs: ``(N, 4)`` states ``[x, ẋ, ϑ, ϑ̇]``
        :param actions: ``(N, 1)`` unclipped actions
        :return: ``(N, 4)``
        """
        s, a, _ = self._check(obs, actions)
        x, x_dot, theta, theta_dot = s.T
        force = self._forces(a)
        total_mass = self.masscart + self.masspole
        polemass_length = self.masspole * self.length
        cos, sin = np.cos(theta), np.sin(theta)
        temp = (force + polemass_length * theta_dot**2 * sin) / total_mass
        theta_acc = (self.gravity * sin - cos * temp) / (self.length * (4.0 / 3.0 - self.masspole * cos**2 / total_mass))
        x_acc = temp - polemass_length * theta_acc * cos / total_mass
        tau = self.tau
        return np.stack([x + tau * x_dot, x_dot + tau * x_acc, theta + tau * theta_dot, theta_dot + tau * theta_acc], axis=1)

    def log_prob(self, obs: np.ndarray, actions: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        """
        Log-density of the two velocity components (``-inf`` if a position is not the deterministic one),
        or the pseudo-likelihood over all four components when ``pseudo_likelihood_std`` is set.
        """
        f = self.deterministic_next(obs, actions)
        s2 = as_batch("next_obs", next_obs, 4, f.shape[0])
        if self.pseudo_likelihood_std is not None:
            sd = self.pseudo_likelihood_std
            return (-0.5 * ((s2 - f) / sd) ** 2 - math.log(sd) - _LOG_SQRT_2PI).sum(axis=1)
        if self.noise_std == 0.0:
            raise deterministic_density_error("This cart-pole task")
        sd = self.noise_std
        vel = [1, 3]
        logp = (-0.5 * ((s2[:, vel] - f[:, vel]) / sd) ** 2 - math.log(sd) - _LOG_SQRT_2PI).sum(axis=1)
        pos = [0, 2]
        pos_ok = np.all(np.abs(s2[:, pos] - f[:, pos]) <= _POSITION_RTOL * (1.0 + np.abs(f[:, pos])), axis=1)
        return np.where(pos_ok, logp, -np.inf)

    def mean(self, obs: np.ndarray, actions: np.ndarray) -> np.ndarray:
        return self.deterministic_next(obs, actions)

    def sample(self, obs: np.ndarray, actions: np.ndarray, rng: RandomSource) -> np.ndarray:
        f = self.deterministic_next(obs, actions)
        noise = rng.standard_normal((f.shape[0], 2)) * self.noise_std
        f[:, [1, 3]] += noise
        return f


class DiscreteCartPoleModel(CartPoleModel):
    """
    Transition model of :class:`DiscreteCartPoleEnv`: the cart-pole dynamics of :class:`CartPoleModel` with the
    force ``-force_mag`` for action 0 and ``+force_mag`` for action 1.

    ``actions`` are action indices, shape ``(N, 1)`` or ``(N,)``, floats or integers equal to 0 or 1 (what a
    buffer stores for a ``Discrete(2)`` space); anything else raises ``ValueError``. The density, the
    deterministic positions and ``stochastic_coordinates = (1, 3)`` are those of :class:`CartPoleModel`.

    :param masscart: cart mass (> 0)
    :param length: pole half-length (> 0), as in gym's CartPole
    :param noise_std: std of the Gaussian noise on the two velocity components (>= 0)
    """

    #: gym's CartPole force (see the module docstring for why not the continuous env's 30)
    force_mag = 10.0

    def __init__(self, masscart: float = 1.0, length: float = 0.5, noise_std: float = 0.05) -> None:
        super().__init__(masscart, length, noise_std)

    def params(self) -> dict[str, Any]:
        return {"masscart": self.masscart, "length": self.length, "noise_std": self.noise_std}

    def _check(self, obs: Any, actions: Any, next_obs: Any = None) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        a = np.asarray(actions, dtype=np.float64)
        if a.ndim == 1:
            a = a[:, None]
        s, a, s2 = super()._check(obs, a, next_obs)
        invalid = ~((a[:, 0] == 0.0) | (a[:, 0] == 1.0))
        if invalid.any():
            rows = np.flatnonzero(invalid)
            raise ValueError(
                f"actions of the discrete cart-pole must be the action indices 0 (force -{self.force_mag:g}) or 1 "
                f"(force +{self.force_mag:g}); rows {rows[:5].tolist()} hold {a[rows[:5], 0].tolist()}"
            )
        return s, a, s2

    def _forces(self, actions: np.ndarray) -> np.ndarray:
        return np.where(actions[:, 0] == 1.0, self.force_mag, -self.force_mag)


class _CartPoleEnv(MisTransferEnv):
    """
    What the continuous and the discrete cart-pole share: observations, reward, termination, initial states and
    rendering. Subclasses set ``transition_model`` and ``action_space`` and then call :meth:`_setup`.
    """

    metadata: dict[str, Any] = {"render_modes": ["rgb_array"], "render_fps": 50}  # noqa: RUF012
    gamma = 0.99
    default_horizon = 200
    transition_model: CartPoleModel

    def _setup(self) -> None:
        pos_x = X_THRESHOLD + CartPoleModel.tau * VELOCITY_BOUND
        pos_theta = THETA_THRESHOLD + CartPoleModel.tau * VELOCITY_BOUND
        high = np.array([pos_x, VELOCITY_BOUND, pos_theta, VELOCITY_BOUND])
        self.observation_space = spaces.Box(-high, high, dtype=np.float64)
        self._task = self.transition_model.params()

    @property
    def stochastic_coordinates(self) -> tuple[int, ...]:
        """Observation indices with transition noise (see :attr:`CartPoleModel.stochastic_coordinates`)."""
        return self.transition_model.stochastic_coordinates

    def reward_fn(self, obs: np.ndarray, actions: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        s, _, _ = self.transition_model._check(obs, actions, next_obs)
        return np.ones(s.shape[0])

    def is_terminal(self, next_obs: np.ndarray) -> np.ndarray:
        s2 = as_batch("next_obs", next_obs, 4)
        return (np.abs(s2[:, 0]) > X_THRESHOLD) | (np.abs(s2[:, 2]) > THETA_THRESHOLD)

    def initial_states(self, n: int, rng: RandomSource) -> np.ndarray:
        return rng.uniform(-0.05, 0.05, size=(n, 4))

    def _render_frame(self, state: np.ndarray) -> np.ndarray:
        # Schematic: track, cart box, pole (drawn with the task's length), the ±2.4 failure limits.
        img = canvas(100, 400)
        track_row, lim = 75, 1.2 * X_THRESHOLD
        fill_rect(img, track_row, track_row, 0, 399, BLACK)
        for edge in (-X_THRESHOLD, X_THRESHOLD):
            col = to_pixel(edge, -lim, lim, 400)
            fill_rect(img, track_row - 6, track_row + 6, col, col, (200, 30, 30))
        cart_col = to_pixel(float(state[0]), -lim, lim, 400)
        fill_rect(img, track_row - 10, track_row - 1, cart_col - 12, cart_col + 12, (40, 40, 160))
        pole_px = min(2.0 * self.transition_model.length * 400 / (2 * lim), 90.0)
        top = (track_row - 10 - pole_px * math.cos(state[2]), cart_col + pole_px * math.sin(state[2]))
        draw_segment(img, (track_row - 10, cart_col), top, (200, 140, 60), half_width=2.0)
        fill_disc(img, track_row - 10, cart_col, 2.5, BLACK)
        return img


class ContinuousCartPoleEnv(_CartPoleEnv):
    """
    Cart-pole with a continuous force and a noisy Euler step (see the module docstring).

    ``gamma = 0.99`` is the documented default discount; registered with ``max_episode_steps=200``.

    :param masscart: cart mass (target 1.0)
    :param length: pole half-length (target 0.5)
    :param noise_std: std of the Gaussian noise on the two velocities; ``None`` means 0.05, or 0 when
        ``pseudo_likelihood_std`` is set. ``noise_std=0`` without pseudo-likelihood is deterministic and
        ``log_prob`` raises.
    :param pseudo_likelihood_std: authors'-code option: deterministic steps and a Gaussian pseudo-likelihood
    :param render_mode: ``None`` or ``"rgb_array"``
    """

    def __init__(
        self,
        masscart: float = 1.0,
        length: float = 0.5,
        noise_std: float | None = None,
        pseudo_likelihood_std: float | None = None,
        render_mode: str | None = None,
    ) -> None:
        super().__init__(render_mode)
        if noise_std is None:
            noise_std = 0.05 if pseudo_likelihood_std is None else 0.0
        self.transition_model = CartPoleModel(masscart, length, noise_std, pseudo_likelihood_std)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)
        self._setup()


class DiscreteCartPoleEnv(_CartPoleEnv):
    """
    Cart-pole with a bang-bang force: ``Discrete(2)``, action 0 pushes with ``-10``, action 1 with ``+10``
    (see the module docstring); otherwise the noisy continuous cart-pole.

    ``step`` takes an action index: a Python or numpy integer (gymnasium's ``Discrete`` convention) or a
    one-element array holding 0 or 1. ``gamma = 0.99``; registered with ``max_episode_steps=200``.

    :param masscart: cart mass (target 1.0)
    :param length: pole half-length (target 0.5)
    :param noise_std: std of the Gaussian noise on the two velocities (default 0.05); ``noise_std=0`` is
        deterministic and ``log_prob`` raises
    :param render_mode: ``None`` or ``"rgb_array"``
    """

    action_space: spaces.Discrete  # type: ignore[assignment]
    transition_model: DiscreteCartPoleModel

    def __init__(
        self, masscart: float = 1.0, length: float = 0.5, noise_std: float = 0.05, render_mode: str | None = None
    ) -> None:
        super().__init__(render_mode)
        self.transition_model = DiscreteCartPoleModel(masscart, length, noise_std)
        self.action_space = spaces.Discrete(2)
        self._setup()
