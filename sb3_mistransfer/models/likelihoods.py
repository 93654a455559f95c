"""
Noise families of estimated transition models.

An estimated model regresses some *modelled variables* ``y = g(s, s')`` on the state and the clipped action and
turns their predicted mean into a density of the observed next state. The family says what ``y`` is and how the
noise enters, so that the estimated density is a density of the same quantity as the exact models of the env
family (and importance weights mixing exact and estimated models stay comparable):

- ``"gaussian"`` (:class:`GaussianLikelihood`, the paper's Section 4 form ``s' = f(s, a) + eps``): ``y`` is the
  change ``s' - s`` (or ``s'``) of the *stochastic coordinates*, ``eps ~ N(0, diag(sigma^2))``. Where the env
  declares deterministic coordinates (cart-pole positions: a function of the previous state, identical in every
  task) only the stochastic ones enter the density, as in the env's exact model; the others are regressed too,
  noise-free, to simulate trajectories. A coordinate observed exactly at a finite bound of the observation space
  is a clipped outcome: it gets the Gaussian tail mass beyond the bound (as the exact LQG model does).
- ``"minigolf"`` (:class:`MinigolfLikelihood`): the minigolf family ``x' = x - k (1 + eps)^2`` with
  ``k = (a l)^2 / (2 d)``, i.e. the ball speed ``sqrt(2 d (x - x'))`` is the clipped action times a gain times
  ``1 + eps``. The model regresses the *gain per unit action* ``z = sqrt(x - x') / a`` (``l / sqrt(2 d)`` in every
  state for the true family, so the regression is easy and its mean stays far from 0 even for the tiniest putts)
  and uses ``z ~ N(mu, (sigma mu)^2)`` with the Jacobian ``1 / (2 a sqrt(x - x'))``. The env truncates ``eps`` to
  ``|eps| <= 1``; the estimated model does not (at ``sigma = 0.3`` the truncation removes 0.27 % of the mass)
  because a support that depends on the estimated ``mu`` would give zero density to real transitions whenever
  ``mu`` is slightly underestimated.

Noise parameters are always fitted from data (or fixed by the user), never read from an env.
"""

import copy
from abc import ABC, abstractmethod
from typing import Any

import numpy as np
from gymnasium import spaces
from scipy.special import log_ndtr

from sb3_mistransfer.common.transitions import TransitionModel, action_bounds
from sb3_mistransfer.models.pseudo_likelihood import REGRESSION_NOISE_FLOOR, PseudoLikelihood

_LOG_SQRT_2PI = 0.5 * np.log(2.0 * np.pi)
# An observation within this relative distance of a finite bound is the clipped outcome (as in the exact models).
_BOUND_RTOL = 1e-9
_TINY_MEAN = 1e-12


class Likelihood(ABC):
    """
    Noise family of an estimated model (see the module docstring).

    Call :meth:`bind` with the spaces before use; :meth:`copy` gives an independent instance (each fitted model
    keeps its own noise parameters). Actions are the unclipped ones; the family clips them to the action space as
    the dynamics did.

    :param noise_std: fixed noise std per modelled variable (a scalar broadcasts); ``None`` fits it from data
    """

    name: str = ""

    def __init__(self, noise_std: float | list[float] | None = None) -> None:
        if noise_std is not None:
            values = np.atleast_1d(np.asarray(noise_std, dtype=np.float64))
            if values.ndim != 1 or not np.all(np.isfinite(values)) or np.any(values <= 0):
                raise ValueError(f"noise_std must be None or positive finite numbers, got {noise_std!r}")
        self.fixed_noise_std = None if noise_std is None else np.atleast_1d(np.asarray(noise_std, dtype=np.float64))
        self.noise_std: np.ndarray = np.ones(0)
        self.obs_dim = 0
        self.pseudo_likelihood: PseudoLikelihood | None = None

    def bind(
        self,
        observation_space: spaces.Box,
        action_space: spaces.Box | spaces.Discrete,
        stochastic_coordinates: tuple[int, ...] | None,
        pseudo_likelihood: PseudoLikelihood | None = None,
    ) -> None:
        """
        :param observation_space: the env family's flat Box observation space
        :param action_space: its action space (the dynamics see Box actions clipped to it; Discrete indices as they are)
        :param stochastic_coordinates: indices carrying the noise (``None``: all)
        :param pseudo_likelihood: the run's setting for (near-)deterministic transitions (``None``: off)
        """
        self.pseudo_likelihood = pseudo_likelihood
        self.obs_dim = int(np.prod(observation_space.shape))
        self.action_low, self.action_high = action_bounds(action_space)
        self.low = np.asarray(observation_space.low, dtype=np.float64).reshape(-1)
        self.high = np.asarray(observation_space.high, dtype=np.float64).reshape(-1)
        coordinates = tuple(range(self.obs_dim)) if stochastic_coordinates is None else tuple(stochastic_coordinates)
        if not coordinates or len(set(coordinates)) != len(coordinates):
            raise ValueError(f"stochastic_coordinates must be distinct observation indices, got {coordinates}")
        if min(coordinates) < 0 or max(coordinates) >= self.obs_dim:
            raise ValueError(f"stochastic_coordinates {coordinates} are not indices of a {self.obs_dim}-D observation")
        self.coordinates = np.array(sorted(coordinates), dtype=np.int64)
        self.deterministic = np.array([i for i in range(self.obs_dim) if i not in coordinates], dtype=np.int64)
        self._check_structure()
        self.noise_std = np.ones(self.n_modelled)
        if self.fixed_noise_std is not None:
            if self.fixed_noise_std.size not in (1, self.n_modelled):
                raise ValueError(
                    f"noise_std has {self.fixed_noise_std.size} values but the model has {self.n_modelled} noisy variables"
                )
            self.noise_std = np.broadcast_to(self.fixed_noise_std, (self.n_modelled,)).astype(np.float64)

    def clip(self, actions: np.ndarray) -> np.ndarray:
        """:return: the actions the dynamics saw."""
        return np.clip(np.asarray(actions, dtype=np.float64).reshape(len(actions), -1), self.action_low, self.action_high)

    def _check_structure(self) -> None:  # noqa: B027  (an optional hook: most families accept any structure)
        """Refuse observation structures the family cannot describe."""

    @property
    def n_modelled(self) -> int:
        """Number of modelled (noisy) variables."""
        return int(self.coordinates.shape[0])

    @property
    def n_auxiliary(self) -> int:
        """Number of deterministic coordinates regressed for simulation only."""
        return int(self.deterministic.shape[0])

    @property
    def noise_is_fixed(self) -> bool:
        return self.fixed_noise_std is not None

    def copy(self) -> "Likelihood":
        return copy.deepcopy(self)

    @abstractmethod
    def targets(self, obs: np.ndarray, actions: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        """``(N, n_modelled)`` regression targets ``y`` of the noisy part."""

    def auxiliary_targets(self, obs: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        """``(N, n_auxiliary)`` regression targets of the deterministic coordinates (their change)."""
        return next_obs[:, self.deterministic] - obs[:, self.deterministic]

    @abstractmethod
    def fit_noise(self, y: np.ndarray, loo_mean: np.ndarray, regression_noise_var: np.ndarray) -> None:
        """
        Fit the noise parameters (unless fixed) by maximum likelihood.

        :param y: ``(n, k)`` training targets
        :param loo_mean: ``(n, k)`` leave-one-out predictions of the training targets
        :param regression_noise_var: ``(k,)`` the regression's own (marginal-likelihood) noise variance of ``y``
        """

    def use_pseudo_likelihood(self, obs: np.ndarray, next_obs: np.ndarray, what: str) -> None:  # noqa: B027
        """
        After :meth:`fit_noise`: where the fitted noise says the transitions are (near-)deterministic, use the run's
        pseudo-likelihood scale instead (:mod:`sb3_mistransfer.models.pseudo_likelihood`). Families whose noise
        cannot vanish keep their fitted noise.

        :param obs: ``(n, obs_dim)`` training states
        :param next_obs: ``(n, obs_dim)`` their next states
        :param what: the model, for the warning
        """

    def censored(self, next_obs: np.ndarray) -> np.ndarray:
        """
        :param next_obs: ``(N, obs_dim)`` next states
        :return: ``(N,)`` which transitions ended clipped at a bound (their regression targets are censored; families
            without bounds: none)
        """
        return np.zeros(np.shape(next_obs)[0], dtype=bool)

    def regression_noise_floor(self) -> np.ndarray | None:
        """:return: ``(k,)`` the least regression noise variance of the GP (``None``: none; see the Gaussian family)."""
        return None

    @abstractmethod
    def log_prob(self, obs: np.ndarray, actions: np.ndarray, next_obs: np.ndarray, mean: np.ndarray) -> np.ndarray:
        """``(N,)`` log-density of ``next_obs`` given the predicted mean ``(N, k)`` of ``y``."""

    @abstractmethod
    def sample(
        self, obs: np.ndarray, actions: np.ndarray, mean: np.ndarray, auxiliary_mean: np.ndarray, rng: np.random.Generator
    ) -> np.ndarray:
        """``(N, obs_dim)`` next states drawn given the predicted means of ``y`` and of the deterministic part."""

    @abstractmethod
    def expected_targets(
        self, model: TransitionModel, obs: np.ndarray, actions: np.ndarray, rng: np.random.Generator
    ) -> np.ndarray:
        """``(N, k)`` ``E[y]`` under another (e.g. exact) model: the ``f_j`` of the RKHS objective."""

    def config(self) -> dict[str, Any]:
        return {"likelihood": self.name, "noise_std": None if self.fixed_noise_std is None else self.fixed_noise_std.tolist()}


class GaussianLikelihood(Likelihood):
    """
    ``s'_S = s_S + f(s, a) + eps`` (or ``s'_S = f(s, a) + eps``), ``eps ~ N(0, diag(sigma^2))`` on the stochastic
    coordinates ``S``; observations at a finite bound of the observation space are clipped outcomes (tail mass).

    :param noise_std: fixed std per stochastic coordinate; ``None``: the regression's marginal-likelihood noise
    :param predict_change: model the change ``s' - s`` (a zero-mean prior then means "the state persists"; the
        paper's literal ``False`` models ``s'`` itself, whose zero prior mean is far from any real next state)
    """

    name = "gaussian"

    def __init__(self, noise_std: float | list[float] | None = None, predict_change: bool = True) -> None:
        super().__init__(noise_std)
        self.predict_change = bool(predict_change)

    def _offset(self, obs: np.ndarray) -> np.ndarray:
        return obs[:, self.coordinates] if self.predict_change else np.zeros((obs.shape[0], self.n_modelled))

    def targets(self, obs: np.ndarray, actions: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        return next_obs[:, self.coordinates] - self._offset(obs)

    def fit_noise(self, y: np.ndarray, loo_mean: np.ndarray, regression_noise_var: np.ndarray) -> None:
        if not self.noise_is_fixed:
            self.noise_std = np.sqrt(np.asarray(regression_noise_var, dtype=np.float64))

    def use_pseudo_likelihood(self, obs: np.ndarray, next_obs: np.ndarray, what: str) -> None:
        pseudo = self.pseudo_likelihood
        if pseudo is None or self.noise_is_fixed:
            return
        if not pseudo.active:
            changes = next_obs[:, self.coordinates] - obs[:, self.coordinates]
            flagged = pseudo.near_deterministic(self.noise_std, changes)
            if not flagged.any():
                return
            pseudo.activate(obs, next_obs, what, self.coordinates[flagged].tolist(), self.noise_std[flagged])
        assert pseudo.scale is not None
        self.noise_std = np.maximum(self.noise_std, pseudo.scale[self.coordinates])

    def censored(self, next_obs: np.ndarray) -> np.ndarray:
        # Any coordinate on a finite bound: the clip may have changed the others too (MountainCar's wall resets the
        # velocity), so such a transition does not show the smooth dynamics a GP regresses.
        next_obs = np.asarray(next_obs, dtype=np.float64)
        finite_high, finite_low = np.isfinite(self.high), np.isfinite(self.low)
        high, low = np.where(finite_high, self.high, 0.0), np.where(finite_low, self.low, 0.0)
        at_high = finite_high & (next_obs >= high - _BOUND_RTOL * np.maximum(1.0, np.abs(high)))
        at_low = finite_low & (next_obs <= low + _BOUND_RTOL * np.maximum(1.0, np.abs(low)))
        return np.any(at_high | at_low, axis=1)

    def regression_noise_floor(self) -> np.ndarray | None:
        """
        :return: under the run's pseudo-likelihood, ``(REGRESSION_NOISE_FLOOR sigma_k)^2`` per modelled coordinate:
            errors far below the pseudo-likelihood's width do not change the weights, and fitting deterministic data
            more exactly only makes the interpolant wilder between and beyond them
        """
        pseudo = self.pseudo_likelihood
        if pseudo is None or pseudo.scale is None or self.noise_is_fixed:
            return None
        return (REGRESSION_NOISE_FLOOR * pseudo.scale[self.coordinates]) ** 2

    def log_prob(self, obs: np.ndarray, actions: np.ndarray, next_obs: np.ndarray, mean: np.ndarray) -> np.ndarray:
        mu = self._offset(obs) + mean
        observed = next_obs[:, self.coordinates]
        sd = self.noise_std[None, :]
        logp = -0.5 * ((observed - mu) / sd) ** 2 - np.log(sd) - _LOG_SQRT_2PI
        high, low = self.high[self.coordinates], self.low[self.coordinates]
        finite_high, finite_low = np.isfinite(high), np.isfinite(low)
        if finite_high.any() or finite_low.any():
            tol_high = _BOUND_RTOL * np.maximum(1.0, np.abs(np.where(finite_high, high, 0.0)))
            tol_low = _BOUND_RTOL * np.maximum(1.0, np.abs(np.where(finite_low, low, 0.0)))
            at_high = finite_high & (observed >= np.where(finite_high, high, np.inf) - tol_high)
            at_low = finite_low & (observed <= np.where(finite_low, low, -np.inf) + tol_low)
            logp = np.where(at_high, log_ndtr((mu - np.where(finite_high, high, 0.0)) / sd), logp)
            logp = np.where(at_low, log_ndtr((np.where(finite_low, low, 0.0) - mu) / sd), logp)
        return logp.sum(axis=1)

    def sample(
        self, obs: np.ndarray, actions: np.ndarray, mean: np.ndarray, auxiliary_mean: np.ndarray, rng: np.random.Generator
    ) -> np.ndarray:
        next_obs = np.empty((obs.shape[0], self.obs_dim))
        noisy = self._offset(obs) + mean + self.noise_std[None, :] * rng.standard_normal(mean.shape)
        next_obs[:, self.coordinates] = noisy
        next_obs[:, self.deterministic] = obs[:, self.deterministic] + auxiliary_mean
        return np.clip(next_obs, self.low, self.high)

    def expected_targets(
        self, model: TransitionModel, obs: np.ndarray, actions: np.ndarray, rng: np.random.Generator
    ) -> np.ndarray:
        mean = getattr(model, "mean", None)
        if callable(mean):
            return np.asarray(mean(obs, actions), dtype=np.float64)[:, self.coordinates] - self._offset(obs)
        return _monte_carlo_targets(self, model, obs, actions, rng)

    def config(self) -> dict[str, Any]:
        return {**super().config(), "predict_change": self.predict_change}


class MinigolfLikelihood(Likelihood):
    """
    ``z = sqrt(x - x') / a ~ N(mu, (sigma mu)^2)`` (``a`` the clipped action): the minigolf family's
    multiplicative speed noise, untruncated (see the module docstring).

    :param noise_std: fixed relative speed-noise std ``sigma``; ``None``: fitted from leave-one-out residuals
    """

    name = "minigolf"

    def _check_structure(self) -> None:
        if self.obs_dim != 1 or self.n_modelled != 1 or self.action_low.shape != (1,):
            raise ValueError("the minigolf likelihood models a 1-D position moved by a 1-D putt")
        if not self.action_low[0] > 0:
            raise ValueError(
                f"the minigolf likelihood needs putts of positive strength (action low > 0), got {self.action_low}"
            )

    def targets(self, obs: np.ndarray, actions: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        return np.sqrt(np.maximum(obs - next_obs, 0.0)) / self.clip(actions)

    def fit_noise(self, y: np.ndarray, loo_mean: np.ndarray, regression_noise_var: np.ndarray) -> None:
        if self.noise_is_fixed:
            return
        usable = loo_mean[:, 0] > 0
        if not usable.any():
            raise ValueError("cannot fit the minigolf noise: every predicted putt gain is non-positive")
        mu = loo_mean[usable, 0]
        self.noise_std = np.array([np.sqrt(np.mean(((y[usable, 0] - mu) / mu) ** 2))])

    def log_prob(self, obs: np.ndarray, actions: np.ndarray, next_obs: np.ndarray, mean: np.ndarray) -> np.ndarray:
        rolled = obs[:, 0] - next_obs[:, 0]
        inside = rolled > 0.0
        root = np.sqrt(np.where(inside, rolled, 1.0))
        strength = self.clip(actions)[:, 0]
        mu = np.maximum(mean[:, 0], _TINY_MEAN)
        sd = self.noise_std[0] * mu
        z = root / strength
        logp = -0.5 * ((z - mu) / sd) ** 2 - np.log(sd) - _LOG_SQRT_2PI - np.log(2.0 * strength * root)
        return np.where(inside, logp, -np.inf)

    def sample(
        self, obs: np.ndarray, actions: np.ndarray, mean: np.ndarray, auxiliary_mean: np.ndarray, rng: np.random.Generator
    ) -> np.ndarray:
        mu = np.maximum(mean[:, 0], _TINY_MEAN)
        root = self.clip(actions)[:, 0] * mu * (1.0 + self.noise_std[0] * rng.standard_normal(mu.shape))
        return np.clip(obs - (root**2)[:, None], self.low, self.high)

    def expected_targets(
        self, model: TransitionModel, obs: np.ndarray, actions: np.ndarray, rng: np.random.Generator
    ) -> np.ndarray:
        return _monte_carlo_targets(self, model, obs, actions, rng)


def _monte_carlo_targets(
    likelihood: Likelihood, model: TransitionModel, obs: np.ndarray, actions: np.ndarray, rng: np.random.Generator
) -> np.ndarray:
    """``E[y]`` under ``model`` from 64 draws per input (for models without a closed-form mean of ``y``)."""
    sample = getattr(model, "sample", None)
    if not callable(sample):
        raise ValueError(f"{type(model).__name__} has neither mean() nor sample(): cannot take the mean of its next states")
    draws = 64
    repeated_obs, repeated_actions = np.repeat(obs, draws, axis=0), np.repeat(actions, draws, axis=0)
    next_obs = np.asarray(sample(repeated_obs, repeated_actions, rng), dtype=np.float64)
    y = likelihood.targets(repeated_obs, repeated_actions, next_obs)
    return y.reshape(obs.shape[0], draws, -1).mean(axis=1)


LIKELIHOODS: dict[str, type[Likelihood]] = {"gaussian": GaussianLikelihood, "minigolf": MinigolfLikelihood}


def make_likelihood(
    spec: str | Likelihood | None, env_default: str | None, noise_std: float | list[float] | None, predict_change: bool
) -> Likelihood:
    """
    Resolve the ``likelihood`` argument of an estimator.

    :param spec: a family name, a :class:`Likelihood` instance, or ``None`` for the env's declared family
    :param env_default: the env's ``transition_noise`` declaration (``None``: ``"gaussian"``)
    :param noise_std: fixed noise std (``None``: fitted)
    :param predict_change: Gaussian family: model the change of the state
    :return: an unbound likelihood
    """
    if isinstance(spec, Likelihood):
        return spec.copy()
    name = spec if spec is not None else (env_default or "gaussian")
    if not isinstance(name, str) or name not in LIKELIHOODS:
        raise ValueError(f"unknown likelihood {name!r}; expected one of {sorted(LIKELIHOODS)} or a Likelihood instance")
    if name == "gaussian":
        return GaussianLikelihood(noise_std, predict_change)
    return LIKELIHOODS[name](noise_std)


__all__ = ["LIKELIHOODS", "GaussianLikelihood", "Likelihood", "MinigolfLikelihood", "make_likelihood"]
