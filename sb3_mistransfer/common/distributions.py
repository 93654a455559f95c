"""
Policy densities: what the estimators need of a policy class, for many parameter vectors and many states at once.

Multiple importance sampling needs ``log pi_theta(a | s)`` of the current policy and of every behaviour policy on
the stored states, and the gradient estimators need scores ``grad_theta log pi_theta(a | s)``. A
:class:`PolicyDensity` is the density of one policy *structure* -- its features or network, its action
distribution, its (fixed) std -- as a function of the parameters ``theta`` that differ between behaviours (the
``policy_params`` a dataset records). Everything is float64 and vectorised over any leading shape; nothing here
depends on a buffer or a learner (as SB3's ``distributions.py`` for its actions).

A density is an action distribution over the outputs of an :class:`OutputMap`:

- :class:`GaussianDensity` (``Box`` actions): ``N(a; f_theta(s), diag(sigma^2))`` with a state-independent std;
- :class:`CategoricalDensity` (``Discrete`` actions): ``softmax(f_theta(s))``; an action is stored as its index in a
  float array of width 1;

where ``f_theta`` is :class:`LinearMap` (``Theta phi(s)``, the ``LinearPolicy``) or the MLP of
:mod:`sb3_mistransfer.common.networks` (the ``MlpPolicy``). Scores are ``J_theta(s)^T c`` for a per-sample cotangent
``c`` on the outputs (Gaussian: ``(a - mu) / sigma^2``; categorical: ``onehot(a) - p``), so one vector-Jacobian
product gives a gradient of many samples at once (:meth:`PolicyDensity.surrogate_gradient`) without forming the
per-sample scores.

Datasets record a behaviour policy as its class name (``"LinearPolicy"``, ``"MlpPolicy"``, or one registered with
:func:`register_policy_density`), the keyword arguments of :meth:`PolicyDensity.kwargs` and ``theta``;
:func:`density_family` rebuilds the density from them.
"""

import math
from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
from scipy.special import log_softmax, logsumexp

from sb3_mistransfer.common.behaviour_check import (
    FALSE_ALARM_RATE,
    BehaviourTest,
    categorical_likelihood_test,
    gaussian_residual_test,
)
from sb3_mistransfer.common.tasks import first_env_attr

# The paper's policy variance sigma_pi^2 = 0.1.
PAPER_LOG_STD = 0.5 * math.log(0.1)
FEATURE_MAPS = ("identity", "polynomial")
_LOG_2PI = math.log(2.0 * math.pi)

#: ``outputs(obs (..., obs_dim)) -> (..., n_outputs)`` at fixed parameters
BoundOutputs = Callable[[np.ndarray], np.ndarray]
#: ``(outputs of a block of rows, the rows) -> cotangents of those rows`` (:meth:`OutputMap.vjp_with`)
CotangentFn = Callable[[np.ndarray, slice], np.ndarray]


# -- output maps -----------------------------------------------------------------------------------------------------


class FeatureMap:
    """
    ``phi(s)``: optional constant 1, then ``(s / scale)^p`` for ``p = 1..degree`` (power-major, no cross terms).

    ``features="identity"`` is ``degree=1``. Minigolf's ``[1, s/20, (s/20)^2, (s/20)^3]`` is
    ``FeatureMap("polynomial", obs_dim=1, degree=3, scale=20, bias=True)``.

    :param features: ``"identity"`` or ``"polynomial"``
    :param obs_dim: observation dimension
    :param degree: highest power for ``"polynomial"`` (ignored for ``"identity"``)
    :param scale: observations are divided by this before taking powers
    :param bias: prepend a constant feature 1
    """

    def __init__(self, features: str, obs_dim: int, degree: int = 3, scale: float = 1.0, bias: bool = False) -> None:
        if features not in FEATURE_MAPS:
            raise ValueError(f"unknown features {features!r}; expected one of {FEATURE_MAPS}")
        if features == "polynomial" and (int(degree) != degree or degree < 1):
            raise ValueError(f"polynomial features need an integer degree >= 1, got {degree!r}")
        if not (isinstance(scale, int | float) and math.isfinite(scale) and scale > 0):
            raise ValueError(f"feature scale must be a positive finite number, got {scale!r}")
        if obs_dim < 1:
            raise ValueError(f"observation dimension must be >= 1, got {obs_dim}")
        self.features = features
        self.obs_dim = int(obs_dim)
        self.degree = 1 if features == "identity" else int(degree)
        self.scale = float(scale)
        self.bias = bool(bias)

    @property
    def n_features(self) -> int:
        return self.obs_dim * self.degree + int(self.bias)

    @property
    def is_identity(self) -> bool:
        """Whether ``phi(s) = s`` (then rollouts skip building the features)."""
        return self.features == "identity" and not self.bias and self.scale == 1.0

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        """
        :param obs: ``(..., obs_dim)``
        :return: ``(..., n_features)``
        """
        scaled = np.asarray(obs, dtype=np.float64) / self.scale
        columns = [scaled**power for power in range(1, self.degree + 1)]
        if self.bias:
            columns.insert(0, np.ones((*scaled.shape[:-1], 1)))
        return np.concatenate(columns, axis=-1)

    def config(self) -> dict[str, Any]:
        return {"features": self.features, "degree": self.degree, "scale": self.scale, "bias": self.bias}


class OutputMap(ABC):
    """
    ``f_theta(s)``: the outputs an action distribution is built on, as a function of the flat parameters ``theta``.

    Subclasses implement the outputs (at one parameter vector, at many, one per row) and vector-Jacobian products,
    which give the scores and surrogate gradients of every density over them.
    """

    #: size of ``theta``
    n_params: int
    #: number of outputs per state
    n_outputs: int
    obs_dim: int

    @abstractmethod
    def outputs(self, theta: np.ndarray, obs: np.ndarray) -> np.ndarray:
        """``(..., n_outputs)`` outputs at ``theta`` of states ``(..., obs_dim)``."""

    @abstractmethod
    def outputs_many(self, thetas: np.ndarray, obs: np.ndarray) -> np.ndarray:
        """``(..., m, n_outputs)`` outputs at each of ``thetas`` ``(m, n_params)``."""

    @abstractmethod
    def outputs_per_row(self, thetas: np.ndarray, index: np.ndarray, obs: np.ndarray) -> np.ndarray:
        """``(N, n_outputs)``: row ``i`` of ``obs`` ``(N, obs_dim)`` at ``thetas[index[i]]`` (``thetas`` ``(m, n_params)``)."""

    @abstractmethod
    def vjp(self, theta: np.ndarray, obs: np.ndarray, cotangents: np.ndarray) -> np.ndarray:
        """``(n_params,)`` ``sum_i J_i^T c_i`` of states ``(N, obs_dim)`` and cotangents ``(N, n_outputs)``."""

    def vjp_with(self, theta: np.ndarray, obs: np.ndarray, cotangent_of: CotangentFn) -> np.ndarray:
        """
        :meth:`vjp` with cotangents computed from the outputs (one forward pass where the map chunks its rows).

        :param cotangent_of: ``(outputs (B, n_outputs), rows slice) -> (B, n_outputs)`` cotangents of those rows
        :return: ``(n_params,)``
        """
        obs = np.asarray(obs, dtype=np.float64).reshape(-1, self.obs_dim)
        return self.vjp(theta, obs, cotangent_of(self.outputs(theta, obs), slice(0, obs.shape[0])))

    @abstractmethod
    def per_sample_vjp(self, theta: np.ndarray, obs: np.ndarray, cotangents: np.ndarray) -> np.ndarray:
        """``(N, n_params)`` ``J_i^T c_i`` of every sample."""

    @abstractmethod
    def config(self) -> dict[str, Any]:
        """The keyword arguments that rebuild the map (JSON)."""

    def bind(self, theta: np.ndarray) -> BoundOutputs:
        """:return: ``outputs`` at fixed ``theta`` (resolved once: the per-step function of rollouts)"""
        theta = np.asarray(theta, dtype=np.float64).copy()
        return lambda obs: self.outputs(theta, obs)

    def check_params(self, theta: np.ndarray) -> np.ndarray:
        theta = np.asarray(theta, dtype=np.float64).reshape(-1)
        if theta.shape[0] != self.n_params:
            raise ValueError(
                f"policy parameter vector has {theta.shape[0]} entries but this policy has {self.n_params} parameters "
                f"({self.describe()})"
            )
        return theta

    def check_many(self, thetas: np.ndarray) -> np.ndarray:
        thetas = np.asarray(thetas, dtype=np.float64)
        if thetas.ndim != 2 or thetas.shape[1] != self.n_params:
            raise ValueError(f"thetas must have shape (m, {self.n_params}), got {thetas.shape}")
        return thetas

    def describe(self) -> str:
        return f"{type(self).__name__} with {self.config()}"


class LinearMap(OutputMap):
    """
    ``Theta phi(s)`` with ``Theta`` of shape ``(n_outputs, n_features)`` flattened row-major into ``theta``.

    :param feature_map: the features ``phi``
    :param n_outputs: number of outputs (action dimensions, or actions of a categorical policy)
    """

    def __init__(self, feature_map: FeatureMap, n_outputs: int) -> None:
        self.feature_map = feature_map
        self.obs_dim = feature_map.obs_dim
        self.n_outputs = int(n_outputs)
        self.n_params = self.n_outputs * feature_map.n_features

    def gain(self, theta: np.ndarray) -> np.ndarray:
        """``(n_outputs, n_features)`` matrix of ``theta``."""
        return self.check_params(theta).reshape(self.n_outputs, self.feature_map.n_features)

    def outputs(self, theta: np.ndarray, obs: np.ndarray) -> np.ndarray:
        return self.feature_map(obs) @ self.gain(theta).T

    def outputs_many(self, thetas: np.ndarray, obs: np.ndarray) -> np.ndarray:
        thetas = self.check_many(thetas)
        gains = thetas.reshape(thetas.shape[0], self.n_outputs, self.feature_map.n_features)
        return np.einsum("...f,maf->...ma", self.feature_map(obs), gains)

    def outputs_per_row(self, thetas: np.ndarray, index: np.ndarray, obs: np.ndarray) -> np.ndarray:
        thetas = self.check_many(thetas)
        gains = thetas.reshape(thetas.shape[0], self.n_outputs, self.feature_map.n_features)
        return np.einsum("nf,naf->na", self.feature_map(obs), gains[np.asarray(index)])

    def vjp(self, theta: np.ndarray, obs: np.ndarray, cotangents: np.ndarray) -> np.ndarray:
        return (np.asarray(cotangents).T @ self.feature_map(obs)).reshape(-1)

    def per_sample_vjp(self, theta: np.ndarray, obs: np.ndarray, cotangents: np.ndarray) -> np.ndarray:
        phi = self.feature_map(obs)
        products = np.asarray(cotangents)[..., :, None] * phi[..., None, :]
        return products.reshape(*products.shape[:-2], self.n_params)

    def bind(self, theta: np.ndarray) -> BoundOutputs:
        gain_t = self.gain(theta).T.copy()
        features = None if self.feature_map.is_identity else self.feature_map
        return lambda obs: (obs if features is None else features(obs)) @ gain_t

    def config(self) -> dict[str, Any]:
        return self.feature_map.config()


# -- densities -------------------------------------------------------------------------------------------------------


class PolicyDensity(ABC):
    """
    ``pi_theta(a | s)`` of one policy structure as a function of its parameters (see the module docstring).

    ``distributions(theta, obs)`` are the per-state parameters of the action distribution (a Gaussian's mean and
    log-std, a categorical's log-probabilities), from which the log-densities of actions and the 2-Rényi divergences
    between two policies of one kind follow without the parameters.

    :param output_map: the outputs the distribution is built on
    :param policy_name: the policy class name datasets record
    """

    #: ``"gaussian"`` or ``"categorical"``: densities of one kind share their distribution arrays
    kind: str = ""

    def __init__(self, output_map: OutputMap, policy_name: str) -> None:
        self.output_map = output_map
        self.policy_name = policy_name
        self.obs_dim = output_map.obs_dim

    @property
    def n_params(self) -> int:
        """Size of ``theta``: the parameters that differ between behaviours (a dataset's ``policy_params``)."""
        return self.output_map.n_params

    @property
    def n_gradient(self) -> int:
        """Coordinates of scores and gradients: ``theta``, then parameters learned besides it (a learned log-std)."""
        return self.n_params

    @property
    def key(self) -> str:
        """The density's identity (class, structure, std): components with one key are evaluated together."""
        return repr((type(self).__name__, self.policy_name, sorted(self.kwargs().items()), self.obs_dim))

    # -- evaluated at one parameter vector ---------------------------------------------------------------------------

    def log_prob(self, theta: np.ndarray, obs: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """
        :param theta: flat parameters
        :param obs: ``(..., obs_dim)``
        :param actions: stored actions ``(..., action_dim)`` (unclipped; an index for a categorical policy)
        :return: ``(...)`` log-densities
        """
        return self.log_prob_of(self.distributions(theta, obs)[..., None, :], actions)[..., 0]

    def log_prob_many(self, thetas: np.ndarray, obs: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """:return: ``(..., m)`` log-densities under each of ``thetas`` ``(m, n_params)``"""
        return self.log_prob_of(self.distributions_many(thetas, obs), actions)

    @abstractmethod
    def distributions(self, theta: np.ndarray, obs: np.ndarray) -> np.ndarray:
        """``(..., k)`` the action distribution at each state."""

    @abstractmethod
    def distributions_many(self, thetas: np.ndarray, obs: np.ndarray) -> np.ndarray:
        """``(..., m, k)`` the action distributions under each of ``thetas``."""

    @abstractmethod
    def distributions_of(self, outputs: np.ndarray) -> np.ndarray:
        """``(..., k)`` distribution arrays of output-map outputs ``(..., n_outputs)``."""

    @abstractmethod
    def log_prob_of(self, distributions: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """``(..., m)`` log-densities of ``actions`` ``(..., action_dim)`` under ``distributions`` ``(..., m, k)``."""

    @abstractmethod
    def log_renyi2(self, distributions_p: np.ndarray, distributions_q: np.ndarray) -> np.ndarray:
        """``(...)`` ``log d_2(P || Q) = log E_Q[(dP/dQ)^2]`` per state, for two distribution arrays of this kind."""

    @abstractmethod
    def score_cotangents(self, distributions: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """``(N, n_outputs)`` the cotangents ``c`` with ``grad_theta log pi = J_theta^T c`` (one distribution each)."""

    def extra_scores(self, distributions: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """``(N, n_gradient - n_params)`` scores of the parameters learned besides ``theta`` (none by default)."""
        return np.zeros((np.shape(actions)[0], 0))

    def score(self, theta: np.ndarray, obs: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """
        ``grad log pi`` of every sample (``n_gradient`` coordinates each).

        :param theta: flat parameters
        :param obs: ``(..., obs_dim)``
        :param actions: ``(..., action_dim)``
        :return: ``(..., n_gradient)``
        """
        obs = np.asarray(obs, dtype=np.float64)
        lead = obs.shape[:-1]
        flat_obs = obs.reshape(-1, self.obs_dim)
        flat_actions = np.asarray(actions, dtype=np.float64).reshape(flat_obs.shape[0], -1)
        distributions = self.distributions(theta, flat_obs)
        cotangents = self.score_cotangents(distributions, flat_actions)
        scores = self.output_map.per_sample_vjp(theta, flat_obs, cotangents)
        extras = self.extra_scores(distributions, flat_actions)
        if extras.shape[1]:
            scores = np.concatenate([scores, extras], axis=1)
        return scores.reshape(*lead, self.n_gradient)

    def surrogate_gradient(
        self, theta: np.ndarray, obs: np.ndarray, actions: np.ndarray, coefficients: np.ndarray
    ) -> np.ndarray:
        """
        ``sum_i c_i grad log pi(a_i | s_i)`` without the per-sample scores (one vector-Jacobian product).

        :param theta: flat parameters
        :param obs: ``(N, obs_dim)``
        :param actions: ``(N, action_dim)``
        :param coefficients: ``(N,)``
        :return: ``(n_gradient,)``
        """
        obs = np.asarray(obs, dtype=np.float64).reshape(-1, self.obs_dim)
        actions = np.asarray(actions, dtype=np.float64).reshape(obs.shape[0], -1)
        coefficients = np.asarray(coefficients, dtype=np.float64).reshape(-1)
        extra_total = np.zeros(self.n_gradient - self.n_params)

        def cotangent_of(outputs: np.ndarray, rows: slice) -> np.ndarray:
            distributions = self.distributions_of(outputs)
            if extra_total.shape[0]:
                extra_total[:] += coefficients[rows] @ self.extra_scores(distributions, actions[rows])
            return self.score_cotangents(distributions, actions[rows]) * coefficients[rows, None]

        gradient = self.output_map.vjp_with(theta, obs, cotangent_of)
        return np.concatenate([gradient, extra_total]) if extra_total.shape[0] else gradient

    # -- sampling ------------------------------------------------------------------------------------------------------

    @abstractmethod
    def sample(self, theta: np.ndarray, obs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """``(..., action_dim)`` actions drawn at states ``(..., obs_dim)``."""

    @abstractmethod
    def sampler(self, theta: np.ndarray) -> Callable[[np.ndarray, np.random.Generator], np.ndarray]:
        """:meth:`sample` at fixed parameters, resolved once (rollouts): same draws, same actions."""

    @abstractmethod
    def sample_per_row(self, thetas: np.ndarray, index: np.ndarray, obs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """``(N, action_dim)``: one action per row of ``obs`` under its parameters ``thetas[index[i]]``."""

    @abstractmethod
    def mode(self, theta: np.ndarray, obs: np.ndarray) -> np.ndarray:
        """``(..., action_dim)`` the most likely action (a Gaussian's mean, a categorical's argmax)."""

    # -- metadata and checks -------------------------------------------------------------------------------------------

    @property
    @abstractmethod
    def action_dim(self) -> int:
        """Width of a stored action (1 for a categorical policy: the action's index)."""

    @abstractmethod
    def kwargs(self) -> dict[str, Any]:
        """The ``policy_kwargs`` (JSON) that rebuild this density with :func:`density_family`."""

    @abstractmethod
    def behaviour_test(
        self,
        theta: np.ndarray,
        obs: np.ndarray,
        actions: np.ndarray,
        mask: np.ndarray,
        false_alarm_rate: float = FALSE_ALARM_RATE,
    ) -> BehaviourTest | None:
        """
        Does this density at ``theta`` explain a component's actions? (:mod:`sb3_mistransfer.common.behaviour_check`)

        :param obs: ``(n, T, obs_dim)``
        :param actions: ``(n, T, action_dim)``
        :param mask: ``(n, T)`` valid steps
        :param false_alarm_rate: probability of flagging correctly recorded data
        :return: the test (None without a valid step)
        """


class GaussianDensity(PolicyDensity):
    """
    ``N(a; f_theta(s), diag(sigma^2))`` with a state-independent std (fixed, or learned alongside ``theta``).

    Distribution arrays are ``[mean, log_std]`` per state (``k = 2 action_dim``).

    :param output_map: the means
    :param log_std: log standard deviation per action dimension (or a scalar)
    :param learn_log_std: whether scores and gradients also carry the log-std coordinates
    :param policy_name: the policy class name datasets record
    """

    kind = "gaussian"

    def __init__(
        self,
        output_map: OutputMap,
        log_std: np.ndarray | float,
        learn_log_std: bool = False,
        policy_name: str = "LinearPolicy",
    ) -> None:
        super().__init__(output_map, policy_name)
        self._action_dim = output_map.n_outputs
        log_std_array = np.broadcast_to(np.asarray(log_std, dtype=np.float64), (self._action_dim,)).copy()
        if not np.all(np.isfinite(log_std_array)):
            raise ValueError(f"policy log_std must be finite, got {log_std_array}")
        self.log_std = log_std_array
        self.learn_log_std = bool(learn_log_std)

    @property
    def action_dim(self) -> int:
        return self._action_dim

    @property
    def n_gradient(self) -> int:
        return self.n_params + (self._action_dim if self.learn_log_std else 0)

    @property
    def key(self) -> str:
        # the std is part of the structure (behaviours of one key differ in theta only)
        return repr((type(self).__name__, self.policy_name, sorted(self.output_map.config().items()), self.obs_dim,
                     self._action_dim, self.log_std.tobytes()))  # fmt: skip

    def mean(self, theta: np.ndarray, obs: np.ndarray) -> np.ndarray:
        """``(..., action_dim)`` means."""
        return self.output_map.outputs(theta, obs)

    def mean_many(self, thetas: np.ndarray, obs: np.ndarray) -> np.ndarray:
        """``(..., m, action_dim)`` means under each of ``thetas``."""
        return self.output_map.outputs_many(thetas, obs)

    def log_prob(self, theta: np.ndarray, obs: np.ndarray, actions: np.ndarray) -> np.ndarray:
        standardized = (actions - self.mean(theta, obs)) * np.exp(-self.log_std)
        return -0.5 * np.sum(standardized**2, axis=-1) - float(np.sum(self.log_std)) - 0.5 * self._action_dim * _LOG_2PI

    def log_prob_many(self, thetas: np.ndarray, obs: np.ndarray, actions: np.ndarray) -> np.ndarray:
        return self.log_prob_of_means(self.mean_many(thetas, obs), actions)

    def log_prob_of_means(self, means: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """``(..., m)`` log-densities of ``actions`` under means ``(..., m, action_dim)`` at this density's std."""
        standardized = (np.asarray(actions, dtype=np.float64)[..., None, :] - means) * np.exp(-self.log_std)
        return -0.5 * np.sum(standardized**2, axis=-1) - float(np.sum(self.log_std)) - 0.5 * self._action_dim * _LOG_2PI

    def _with_log_std(self, means: np.ndarray) -> np.ndarray:
        return np.concatenate([means, np.broadcast_to(self.log_std, means.shape)], axis=-1)

    def distributions(self, theta: np.ndarray, obs: np.ndarray) -> np.ndarray:
        return self._with_log_std(self.mean(theta, obs))

    def distributions_of(self, outputs: np.ndarray) -> np.ndarray:
        return self._with_log_std(outputs)

    def distributions_many(self, thetas: np.ndarray, obs: np.ndarray) -> np.ndarray:
        return self._with_log_std(self.mean_many(thetas, obs))

    def log_prob_of(self, distributions: np.ndarray, actions: np.ndarray) -> np.ndarray:
        a = self._action_dim
        means, log_std = distributions[..., :a], distributions[..., a:]
        standardized = (np.asarray(actions, dtype=np.float64)[..., None, :] - means) * np.exp(-log_std)
        return -0.5 * np.sum(standardized**2, axis=-1) - np.sum(log_std, axis=-1) - 0.5 * a * _LOG_2PI

    def log_renyi2(self, distributions_p: np.ndarray, distributions_q: np.ndarray) -> np.ndarray:
        from sb3_mistransfer.estimators.divergence import gaussian_log_renyi2

        a = self._action_dim
        return gaussian_log_renyi2(
            distributions_p[..., :a], distributions_p[..., a:], distributions_q[..., :a], distributions_q[..., a:]
        )

    def score_cotangents(self, distributions: np.ndarray, actions: np.ndarray) -> np.ndarray:
        return (actions - distributions[..., : self._action_dim]) * np.exp(-2.0 * self.log_std)

    def extra_scores(self, distributions: np.ndarray, actions: np.ndarray) -> np.ndarray:
        if not self.learn_log_std:
            return np.zeros((np.shape(actions)[0], 0))
        residual = actions - distributions[..., : self._action_dim]
        return residual**2 * np.exp(-2.0 * self.log_std) - 1.0

    def sample(self, theta: np.ndarray, obs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        mean = self.mean(theta, obs)
        return mean + np.exp(self.log_std) * rng.standard_normal(mean.shape)

    def sampler(self, theta: np.ndarray) -> Callable[[np.ndarray, np.random.Generator], np.ndarray]:
        outputs, std = self.output_map.bind(theta), np.exp(self.log_std)

        def sample(obs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
            mean = outputs(obs)
            return mean + std * rng.standard_normal(mean.shape)

        return sample

    def sample_per_row(self, thetas: np.ndarray, index: np.ndarray, obs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        mean = self.output_map.outputs_per_row(thetas, index, obs)
        return mean + np.exp(self.log_std) * rng.standard_normal(mean.shape)

    def mode(self, theta: np.ndarray, obs: np.ndarray) -> np.ndarray:
        return self.mean(theta, obs)

    def kwargs(self) -> dict[str, Any]:
        log_std = [float(v) for v in self.log_std]
        return {**self.output_map.config(), "log_std_init": log_std[0] if len(set(log_std)) == 1 else log_std}

    def behaviour_test(
        self,
        theta: np.ndarray,
        obs: np.ndarray,
        actions: np.ndarray,
        mask: np.ndarray,
        false_alarm_rate: float = FALSE_ALARM_RATE,
    ) -> BehaviourTest | None:
        valid_obs, valid_actions = obs[mask], actions[mask]
        if valid_obs.shape[0] == 0:
            return None
        return gaussian_residual_test(valid_actions - self.mean(theta, valid_obs), self.log_std, false_alarm_rate)


class CategoricalDensity(PolicyDensity):
    """
    ``softmax(f_theta(s))`` over ``n_actions`` actions; an action is stored as its index (a float of width 1).

    Distribution arrays are the log-probabilities of the actions (``k = n_actions``).

    :param output_map: the logits
    :param policy_name: the policy class name datasets record
    """

    kind = "categorical"

    def __init__(self, output_map: OutputMap, policy_name: str = "LinearPolicy") -> None:
        super().__init__(output_map, policy_name)
        if output_map.n_outputs < 2:
            raise ValueError(f"a categorical policy needs at least 2 actions, got {output_map.n_outputs}")
        self.n_actions = output_map.n_outputs

    @property
    def action_dim(self) -> int:
        return 1

    def indices(self, actions: np.ndarray) -> np.ndarray:
        """``(...)`` integer action indices of stored actions ``(..., 1)`` (refusing anything else)."""
        values = np.asarray(actions, dtype=np.float64)[..., 0]
        indices = values.astype(np.int64)
        if np.any(indices != values) or np.any(indices < 0) or np.any(indices >= self.n_actions):
            bad = values[(indices != values) | (indices < 0) | (indices >= self.n_actions)]
            raise ValueError(f"actions of a categorical policy are indices 0..{self.n_actions - 1}, got {bad[:5].tolist()}")
        return indices

    def distributions(self, theta: np.ndarray, obs: np.ndarray) -> np.ndarray:
        return log_softmax(self.output_map.outputs(theta, obs), axis=-1)

    def distributions_of(self, outputs: np.ndarray) -> np.ndarray:
        return log_softmax(outputs, axis=-1)

    def distributions_many(self, thetas: np.ndarray, obs: np.ndarray) -> np.ndarray:
        return log_softmax(self.output_map.outputs_many(thetas, obs), axis=-1)

    def log_prob_of(self, distributions: np.ndarray, actions: np.ndarray) -> np.ndarray:
        indices = self.indices(actions)[..., None, None]
        chosen = np.take_along_axis(distributions, np.broadcast_to(indices, (*distributions.shape[:-1], 1)), axis=-1)
        return chosen[..., 0]

    def log_renyi2(self, distributions_p: np.ndarray, distributions_q: np.ndarray) -> np.ndarray:
        return logsumexp(2.0 * distributions_p - distributions_q, axis=-1)

    def score_cotangents(self, distributions: np.ndarray, actions: np.ndarray) -> np.ndarray:
        onehot = np.zeros(distributions.shape)
        np.put_along_axis(onehot, self.indices(actions)[..., None], 1.0, axis=-1)
        return onehot - np.exp(distributions)

    def _draw(self, log_probs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        # inverse CDF: one uniform per state, so a row's draw comes from its own position in the stream
        uniforms = rng.random(log_probs.shape[:-1])
        cumulative = np.cumsum(np.exp(log_probs), axis=-1)
        index = np.minimum(np.sum(cumulative < uniforms[..., None] * cumulative[..., -1:], axis=-1), self.n_actions - 1)
        return index[..., None].astype(np.float64)

    def sample(self, theta: np.ndarray, obs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        return self._draw(self.distributions(theta, obs), rng)

    def sampler(self, theta: np.ndarray) -> Callable[[np.ndarray, np.random.Generator], np.ndarray]:
        outputs = self.output_map.bind(theta)
        return lambda obs, rng: self._draw(log_softmax(outputs(obs), axis=-1), rng)

    def sample_per_row(self, thetas: np.ndarray, index: np.ndarray, obs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        return self._draw(log_softmax(self.output_map.outputs_per_row(thetas, index, obs), axis=-1), rng)

    def mode(self, theta: np.ndarray, obs: np.ndarray) -> np.ndarray:
        return np.argmax(self.output_map.outputs(theta, obs), axis=-1)[..., None].astype(np.float64)

    def kwargs(self) -> dict[str, Any]:
        return {**self.output_map.config(), "n_actions": self.n_actions}

    def behaviour_test(
        self,
        theta: np.ndarray,
        obs: np.ndarray,
        actions: np.ndarray,
        mask: np.ndarray,
        false_alarm_rate: float = FALSE_ALARM_RATE,
    ) -> BehaviourTest | None:
        valid_obs = obs[mask]
        if valid_obs.shape[0] == 0:
            return None
        log_probs = self.distributions(theta, valid_obs)
        return categorical_likelihood_test(log_probs, self.indices(actions[mask]), false_alarm_rate)


# -- the registry of policy classes ----------------------------------------------------------------------------------

#: ``(policy_kwargs, obs_dim, action_dim, learn_log_std) -> density`` of a policy class
DensityFactory = Callable[[Mapping[str, Any], int, int, bool], PolicyDensity]
#: the ``LinearPolicy`` keyword arguments that define its feature map
FEATURE_KEYS = ("features", "degree", "scale", "bias")
#: policy keyword arguments that do not change a density (learning settings)
NON_DENSITY_KEYS = frozenset({"learn_log_std", "theta_init", "optimizer_class", "optimizer_kwargs", "ortho_init"})


def _check_keys(policy: str, kwargs: Mapping[str, Any], allowed: set[str]) -> None:
    unknown = set(kwargs) - allowed - NON_DENSITY_KEYS
    if unknown:
        raise ValueError(
            f"unknown {policy} policy_kwargs {sorted(unknown)}; expected a subset of {sorted(allowed | NON_DENSITY_KEYS)}"
        )


def _distribution(
    policy: str, output: Callable[[int], OutputMap], kwargs: Mapping[str, Any], action_dim: int, learn_log_std: bool
) -> PolicyDensity:
    n_actions = kwargs.get("n_actions")
    if n_actions is not None:
        if isinstance(n_actions, bool) or int(n_actions) != n_actions or n_actions < 2 or action_dim != 1:
            raise ValueError(f"n_actions must be an integer >= 2 with actions of width 1, got {n_actions!r}")
        return CategoricalDensity(output(int(n_actions)), policy)
    log_std = np.asarray(kwargs.get("log_std_init", PAPER_LOG_STD), dtype=np.float64)
    return GaussianDensity(output(action_dim), log_std, learn_log_std, policy)


def linear_density(kwargs: Mapping[str, Any], obs_dim: int, action_dim: int, learn_log_std: bool = False) -> PolicyDensity:
    """The density of ``LinearPolicy`` (Gaussian; categorical when ``policy_kwargs`` has ``n_actions``)."""
    _check_keys("LinearPolicy", kwargs, {*FEATURE_KEYS, "log_std_init", "n_actions"})
    feature_map = FeatureMap(
        kwargs.get("features", "identity"),
        obs_dim,
        degree=kwargs.get("degree", 3),
        scale=kwargs.get("scale", 1.0),
        bias=kwargs.get("bias", False),
    )
    return _distribution("LinearPolicy", lambda n: LinearMap(feature_map, n), kwargs, action_dim, learn_log_std)


def mlp_density(kwargs: Mapping[str, Any], obs_dim: int, action_dim: int, learn_log_std: bool = False) -> PolicyDensity:
    """The density of ``MlpPolicy`` (Gaussian; categorical when ``policy_kwargs`` has ``n_actions``)."""
    from sb3_mistransfer.common.networks import DEFAULT_ACTIVATION, DEFAULT_NET_ARCH, MlpMap

    _check_keys("MlpPolicy", kwargs, {"net_arch", "activation_fn", "log_std_init", "n_actions"})
    net_arch = kwargs.get("net_arch", DEFAULT_NET_ARCH)
    activation = kwargs.get("activation_fn", DEFAULT_ACTIVATION)
    return _distribution("MlpPolicy", lambda n: MlpMap(obs_dim, n, net_arch, activation), kwargs, action_dim, learn_log_std)


POLICY_DENSITIES: dict[str, DensityFactory] = {"LinearPolicy": linear_density, "MlpPolicy": mlp_density}


def register_policy_density(policy: str, factory: DensityFactory) -> None:
    """
    Make the density of a custom policy class known to datasets and learners.

    :param policy: the class name components record
    :param factory: ``(policy_kwargs, obs_dim, action_dim, learn_log_std) -> PolicyDensity``
    """
    if not isinstance(policy, str) or not policy:
        raise ValueError(f"a policy name must be a non-empty string, got {policy!r}")
    POLICY_DENSITIES[policy] = factory


def density_family(
    policy: str, policy_kwargs: Mapping[str, Any] | None, obs_dim: int, action_dim: int, learn_log_std: bool = False
) -> PolicyDensity:
    """
    The density of a recorded behaviour policy (class name + kwargs).

    :param policy: policy class name as stored in a dataset
    :param policy_kwargs: its keyword arguments
    :param obs_dim: observation dimension
    :param action_dim: width of a stored action
    :param learn_log_std: include learned log-std coordinates in the scores
    :return: the density
    """
    if policy not in POLICY_DENSITIES:
        raise ValueError(
            f"behaviour policy {policy!r} has no known density; supported policy classes: {sorted(POLICY_DENSITIES)} "
            "(register another with sb3_mistransfer.common.distributions.register_policy_density)"
        )
    return POLICY_DENSITIES[policy](dict(policy_kwargs or {}), obs_dim, action_dim, learn_log_std)


def density_for_spaces(
    policy: str, policy_kwargs: Mapping[str, Any] | None, observation_space: Any, action_space: Any
) -> PolicyDensity:
    """
    :func:`density_family` of a behaviour policy on an env's spaces: a ``Box`` action space gives a Gaussian, a
    ``Discrete(n)`` one a categorical over its ``n`` actions (``n_actions`` is added to the kwargs).

    :param observation_space: a ``Box`` space (flattened)
    :param action_space: a ``Box`` or ``Discrete`` space
    :raises ValueError: for any other space
    """
    from gymnasium import spaces

    if not isinstance(observation_space, spaces.Box):
        raise ValueError(f"observation spaces must be Box, got {observation_space}")
    kwargs = dict(policy_kwargs or {})
    obs_dim = int(np.prod(observation_space.shape))
    if isinstance(action_space, spaces.Discrete):
        kwargs["n_actions"] = int(action_space.n)
        return density_family(policy, kwargs, obs_dim, 1)
    if isinstance(action_space, spaces.Box):
        return density_family(policy, kwargs, obs_dim, int(np.prod(action_space.shape)))
    raise ValueError(f"action spaces must be Box or Discrete, got {action_space}")


# -- what an env may declare about the policies of its tasks -------------------------------------------------------


def declared_policy_features(env: Any) -> Mapping[str, Any] | None:
    """
    :param env: a gymnasium env (read through its wrappers) or a VecEnv (its first sub-env)
    :return: the env's ``policy_features`` declaration, or None
    """
    return first_env_attr(env, "policy_features")


def with_declared_features(
    policy: str, policy_kwargs: Mapping[str, Any] | None, declared: Mapping[str, Any] | None
) -> dict[str, Any] | None:
    """
    An env may declare the features a linear policy of it should use (``policy_features``, e.g. minigolf's
    ``[1, s/20, (s/20)^2, (s/20)^3]``): they apply when the user's ``policy_kwargs`` choose no feature at all.

    :param policy: policy class name
    :param policy_kwargs: the user's policy keyword arguments
    :param declared: the env's ``policy_features`` (``None`` when it declares none)
    :return: the policy keyword arguments to use
    """
    if policy != "LinearPolicy" or not declared or any(key in (policy_kwargs or {}) for key in FEATURE_KEYS):
        return None if policy_kwargs is None else dict(policy_kwargs)
    unknown = set(declared) - set(FEATURE_KEYS)
    if unknown:
        raise ValueError(f"the env's policy_features has unknown keys {sorted(unknown)}; expected a subset of {FEATURE_KEYS}")
    return {**dict(declared), **dict(policy_kwargs or {})}


__all__ = [
    "FEATURE_KEYS",
    "PAPER_LOG_STD",
    "POLICY_DENSITIES",
    "CategoricalDensity",
    "FeatureMap",
    "GaussianDensity",
    "LinearMap",
    "OutputMap",
    "PolicyDensity",
    "declared_policy_features",
    "density_family",
    "linear_density",
    "mlp_density",
    "register_policy_density",
    "with_declared_features",
]
