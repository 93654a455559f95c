"""
Numpy side of the linear-Gaussian policy: feature maps and the density family used by the estimators.

``pi_theta(a | s) = N(a; Theta phi(s), diag(sigma^2))`` with ``Theta`` of shape ``(action_dim, n_features)``
flattened row-major into ``theta``. Densities and scores are closed forms in float64, vectorised over any
leading batch shape, so log-densities of stored trajectories under many behaviour policies never go through
torch.
"""

import math
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

# The paper's policy variance sigma_pi^2 = 0.1.
PAPER_LOG_STD = 0.5 * math.log(0.1)
FEATURE_MAPS = ("identity", "polynomial")
_LOG_2PI = math.log(2.0 * math.pi)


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


class LinearGaussianFamily:
    """
    Closed-form log-density, score and sampler of a linear-Gaussian policy with a given (fixed) std.

    :param feature_map: the features ``phi``
    :param action_dim: action dimension
    :param log_std: log standard deviation per action dimension ``(action_dim,)`` (or a scalar)
    :param learn_log_std: whether scores also include the derivative with respect to ``log_std``
    """

    def __init__(
        self, feature_map: FeatureMap, action_dim: int, log_std: np.ndarray | float, learn_log_std: bool = False
    ) -> None:
        self.feature_map = feature_map
        self.action_dim = int(action_dim)
        log_std_array = np.broadcast_to(np.asarray(log_std, dtype=np.float64), (self.action_dim,)).copy()
        if not np.all(np.isfinite(log_std_array)):
            raise ValueError(f"policy log_std must be finite, got {log_std_array}")
        self.log_std = log_std_array
        self.learn_log_std = bool(learn_log_std)

    @property
    def n_mean_params(self) -> int:
        return self.action_dim * self.feature_map.n_features

    @property
    def n_params(self) -> int:
        """Size of the parameter vector the scores refer to (mean parameters, then log-std if learned)."""
        return self.n_mean_params + (self.action_dim if self.learn_log_std else 0)

    def _gain(self, theta: np.ndarray) -> np.ndarray:
        theta = np.asarray(theta, dtype=np.float64).reshape(-1)
        if theta.shape[0] != self.n_mean_params:
            raise ValueError(
                f"policy parameter vector has {theta.shape[0]} entries but this policy has {self.n_mean_params} "
                f"mean parameters ({self.action_dim} actions x {self.feature_map.n_features} features)"
            )
        return theta.reshape(self.action_dim, self.feature_map.n_features)

    def mean(self, theta: np.ndarray, obs: np.ndarray, features: np.ndarray | None = None) -> np.ndarray:
        """
        :param theta: flat mean parameters
        :param obs: ``(..., obs_dim)``
        :param features: precomputed ``phi(obs)`` (optional)
        :return: ``(..., action_dim)``
        """
        phi = self.feature_map(obs) if features is None else features
        return phi @ self._gain(theta).T

    def log_prob(
        self, theta: np.ndarray, obs: np.ndarray, actions: np.ndarray, features: np.ndarray | None = None
    ) -> np.ndarray:
        """
        :param theta: flat mean parameters
        :param obs: ``(..., obs_dim)``
        :param actions: unclipped actions ``(..., action_dim)``
        :param features: precomputed ``phi(obs)`` (optional)
        :return: ``(...)`` log-density, summed over action dimensions
        """
        standardized = (actions - self.mean(theta, obs, features)) * np.exp(-self.log_std)
        return -0.5 * np.sum(standardized**2, axis=-1) - float(np.sum(self.log_std)) - 0.5 * self.action_dim * _LOG_2PI

    def mean_many(self, thetas: np.ndarray, obs: np.ndarray) -> np.ndarray:
        """
        Means under several parameter vectors at once (same features).

        :param thetas: ``(m, n_mean_params)`` flat mean parameters
        :param obs: ``(..., obs_dim)``
        :return: ``(..., m, action_dim)``
        """
        thetas = np.asarray(thetas, dtype=np.float64)
        if thetas.ndim != 2 or thetas.shape[1] != self.n_mean_params:
            raise ValueError(f"thetas must have shape (m, {self.n_mean_params}), got {thetas.shape}")
        gains = thetas.reshape(thetas.shape[0], self.action_dim, self.feature_map.n_features)
        return np.einsum("...f,maf->...ma", self.feature_map(obs), gains)

    def log_prob_many(self, thetas: np.ndarray, obs: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """
        Log-densities under several parameter vectors at once (same features and std).

        :param thetas: ``(m, n_mean_params)`` flat mean parameters
        :param obs: ``(..., obs_dim)``
        :param actions: unclipped actions ``(..., action_dim)``
        :return: ``(..., m)``
        """
        return self.log_prob_of_means(self.mean_many(thetas, obs), actions)

    def log_prob_of_means(self, means: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """
        :param means: ``(..., m, action_dim)`` means (of several parameter vectors, from :meth:`mean_many`)
        :param actions: unclipped actions ``(..., action_dim)``
        :return: ``(..., m)`` log-densities at this family's std
        """
        standardized = (np.asarray(actions, dtype=np.float64)[..., None, :] - means) * np.exp(-self.log_std)
        return -0.5 * np.sum(standardized**2, axis=-1) - float(np.sum(self.log_std)) - 0.5 * self.action_dim * _LOG_2PI

    def score(self, theta: np.ndarray, obs: np.ndarray, actions: np.ndarray, features: np.ndarray | None = None) -> np.ndarray:
        """
        ``grad log pi``: ``(a - mu)_k phi_f / sigma_k^2`` for the mean, ``((a - mu)^2 / sigma^2 - 1)`` for log-std.

        :param theta: flat mean parameters
        :param obs: ``(..., obs_dim)``
        :param actions: ``(..., action_dim)``
        :param features: precomputed ``phi(obs)`` (optional)
        :return: ``(..., n_params)``
        """
        phi = self.feature_map(obs) if features is None else features
        residual = actions - phi @ self._gain(theta).T
        precision = np.exp(-2.0 * self.log_std)
        mean_score = (residual * precision)[..., :, None] * phi[..., None, :]
        mean_score = mean_score.reshape(*mean_score.shape[:-2], self.n_mean_params)
        if not self.learn_log_std:
            return mean_score
        return np.concatenate([mean_score, residual**2 * precision - 1.0], axis=-1)

    def sample(self, theta: np.ndarray, obs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """
        :param theta: flat mean parameters
        :param obs: ``(..., obs_dim)``
        :param rng: numpy random generator
        :return: unclipped actions ``(..., action_dim)``
        """
        mean = self.mean(theta, obs)
        return mean + np.exp(self.log_std) * rng.standard_normal(mean.shape)

    def sampler(self, theta: np.ndarray) -> Callable[[np.ndarray, np.random.Generator], np.ndarray]:
        """
        :meth:`sample` at fixed parameters, for rollouts: the gain, the std and the feature map are resolved once,
        and identity features are the observations themselves. Same arithmetic and the same draws as
        :meth:`sample`, so the actions are identical.

        :param theta: flat mean parameters
        :return: ``sample(obs (..., obs_dim), rng) -> unclipped actions (..., action_dim)``
        """
        gain_t = self._gain(theta).T
        std = np.exp(self.log_std)
        fm = self.feature_map
        features = None if (fm.features == "identity" and not fm.bias and fm.scale == 1.0) else fm

        def sample(obs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
            mean = (obs if features is None else features(obs)) @ gain_t
            return mean + std * rng.standard_normal(mean.shape)

        return sample

    def sample_per_row(self, thetas: np.ndarray, obs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """
        One action per row, each under its own parameters (a batch of episodes of several behaviour policies).

        :param thetas: ``(N, n_mean_params)`` flat mean parameters of each row
        :param obs: ``(N, obs_dim)``
        :param rng: numpy random generator (one ``(N, action_dim)`` standard-normal draw)
        :return: unclipped actions ``(N, action_dim)``
        """
        thetas = np.asarray(thetas, dtype=np.float64)
        if thetas.ndim != 2 or thetas.shape[1] != self.n_mean_params:
            raise ValueError(f"thetas must have shape (N, {self.n_mean_params}), got {thetas.shape}")
        gains = thetas.reshape(thetas.shape[0], self.action_dim, self.feature_map.n_features)
        mean = np.einsum("nf,naf->na", self.feature_map(obs), gains)
        return mean + np.exp(self.log_std) * rng.standard_normal(mean.shape)

    def density_kwargs(self) -> dict[str, Any]:
        """The ``policy_kwargs`` (JSON) that rebuild this density: feature map and the std it was sampled with."""
        log_std = [float(v) for v in self.log_std]
        return {**self.feature_map.config(), "log_std_init": log_std[0] if len(set(log_std)) == 1 else log_std}


#: the ``LinearPolicy`` keyword arguments that define its feature map
FEATURE_KEYS = ("features", "degree", "scale", "bias")
_DENSITY_KEYS = {*FEATURE_KEYS, "log_std_init"}
_IGNORED_KEYS = {"learn_log_std", "theta_init", "optimizer_class", "optimizer_kwargs"}


def linear_gaussian_family(
    policy_kwargs: Mapping[str, Any] | None, obs_dim: int, action_dim: int, learn_log_std: bool = False
) -> LinearGaussianFamily:
    """
    Density family of ``LinearPolicy`` with the given ``policy_kwargs``.

    :param policy_kwargs: ``LinearPolicy`` keyword arguments (only the density-relevant ones are used)
    :param obs_dim: observation dimension
    :param action_dim: action dimension
    :param learn_log_std: include log-std derivatives in the scores
    :return: the family
    """
    kwargs = dict(policy_kwargs or {})
    unknown = set(kwargs) - _DENSITY_KEYS - _IGNORED_KEYS
    if unknown:
        raise ValueError(
            f"unknown LinearPolicy policy_kwargs {sorted(unknown)}; "
            f"expected a subset of {sorted(_DENSITY_KEYS | _IGNORED_KEYS)}"
        )
    feature_map = FeatureMap(
        kwargs.get("features", "identity"),
        obs_dim,
        degree=kwargs.get("degree", 3),
        scale=kwargs.get("scale", 1.0),
        bias=kwargs.get("bias", False),
    )
    log_std = kwargs.get("log_std_init", PAPER_LOG_STD)
    return LinearGaussianFamily(feature_map, action_dim, np.asarray(log_std, dtype=np.float64), learn_log_std)


def declared_policy_features(env: Any) -> Mapping[str, Any] | None:
    """
    :param env: a gymnasium env (read through its wrappers) or a VecEnv (its first sub-env)
    :return: the env's ``policy_features`` declaration, or None
    """
    try:
        if hasattr(env, "get_attr"):  # a VecEnv
            return env.get_attr("policy_features", indices=[0])[0]
        return env.get_wrapper_attr("policy_features")
    except AttributeError:
        return None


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


# Behaviour-policy classes whose densities the estimators can evaluate, by the name stored in datasets.
POLICY_FAMILIES = {"LinearPolicy": linear_gaussian_family}


def density_family(
    policy: str, policy_kwargs: Mapping[str, Any] | None, obs_dim: int, action_dim: int
) -> LinearGaussianFamily:
    """
    Density family of a recorded behaviour policy (class name + kwargs).

    :param policy: policy class name as stored in a dataset
    :param policy_kwargs: its keyword arguments
    :param obs_dim: observation dimension
    :param action_dim: action dimension
    :return: the density family
    """
    if policy not in POLICY_FAMILIES:
        raise ValueError(
            f"behaviour policy {policy!r} has no known density; supported policy classes: {sorted(POLICY_FAMILIES)}"
        )
    return POLICY_FAMILIES[policy](policy_kwargs, obs_dim, action_dim)
