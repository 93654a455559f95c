"""Policies for MISGPOMDP: the linear-Gaussian policy of the paper, as an SB3 ``BasePolicy``."""

from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import Schedule
from torch import nn

from sb3_mistransfer.common.linear_gaussian import PAPER_LOG_STD, FeatureMap, LinearGaussianFamily


class LinearPolicy(BasePolicy):
    """
    Linear-Gaussian policy ``a ~ N(Theta phi(s), diag(sigma^2))`` in float64.

    The mean parameters ``Theta`` (``action_dim x n_features``, flattened row-major) are what MISGPOMDP learns;
    the std is fixed at ``exp(log_std_init)`` unless ``learn_log_std=True``. Densities and scores used by the
    estimators come from :meth:`density_family` (closed forms in numpy); torch holds the parameters for the
    optimizer, ``predict`` and ``save``/``load``. Box spaces of any shape are flattened (as SB3's policies do):
    ``obs_dim`` and ``action_dim`` are the products of their shapes, and ``predict`` returns actions of the action
    space's shape and dtype.

    :param observation_space: a ``Box`` observation space (flattened)
    :param action_space: a ``Box`` action space (flattened)
    :param lr_schedule: learning-rate schedule (the optimizer's initial learning rate is ``lr_schedule(1)``)
    :param use_sde: must be False (kept for SB3's policy constructor signature)
    :param features: ``"identity"`` or ``"polynomial"``
    :param degree: degree of the polynomial features
    :param scale: observations are divided by ``scale`` before the features are taken
    :param bias: add a constant feature
    :param log_std_init: initial log standard deviation (default ``log sqrt(0.1)``, the paper's sigma^2 = 0.1);
        a float or one value per action dimension
    :param learn_log_std: learn the log-std along with the mean (otherwise it is a fixed buffer)
    :param theta_init: flat initial mean parameters (default zeros)
    :param optimizer_class: torch optimizer class (the algorithm takes *ascent* steps by negating the gradient)
    :param optimizer_kwargs: extra optimizer keyword arguments
    """

    log_std: th.Tensor

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        lr_schedule: Schedule,
        use_sde: bool = False,
        features: str = "identity",
        degree: int = 3,
        scale: float = 1.0,
        bias: bool = False,
        log_std_init: float | list[float] = PAPER_LOG_STD,
        learn_log_std: bool = False,
        theta_init: list[float] | np.ndarray | None = None,
        optimizer_class: type[th.optim.Optimizer] = th.optim.SGD,
        optimizer_kwargs: dict[str, Any] | None = None,
    ) -> None:
        if use_sde:
            raise ValueError("LinearPolicy does not support gSDE (use_sde=True)")
        for name, space in (("observation", observation_space), ("action", action_space)):
            if not isinstance(space, spaces.Box) or int(np.prod(space.shape)) < 1:
                raise ValueError(f"LinearPolicy needs a non-empty Box {name} space, got {space}")
        super().__init__(
            observation_space,
            action_space,
            optimizer_class=optimizer_class,
            optimizer_kwargs=optimizer_kwargs,
            normalize_images=False,
            squash_output=False,
        )
        self.features = features
        self.degree = degree
        self.scale = scale
        self.bias = bias
        self.log_std_init = log_std_init
        self.learn_log_std = learn_log_std
        self.theta_init = None if theta_init is None else [float(v) for v in np.asarray(theta_init).reshape(-1)]
        self.obs_dim = int(np.prod(observation_space.shape))  # type: ignore[arg-type]
        self.action_dim = int(np.prod(action_space.shape))  # type: ignore[arg-type]
        # predict() returns actions of the action space's dtype (float32 for most envs), as SB3's policies do
        self._action_dtype = th.as_tensor(np.zeros(0, dtype=action_space.dtype)).dtype
        self.feature_map = FeatureMap(features, self.obs_dim, degree=degree, scale=scale, bias=bias)
        n_features = self.feature_map.n_features

        initial = np.zeros(self.action_dim * n_features) if self.theta_init is None else np.asarray(self.theta_init)
        if initial.shape[0] != self.action_dim * n_features or not np.all(np.isfinite(initial)):
            raise ValueError(
                f"theta_init must hold {self.action_dim * n_features} finite values "
                f"({self.action_dim} actions x {n_features} features), got {self.theta_init}"
            )
        self.theta = nn.Parameter(th.as_tensor(initial.reshape(self.action_dim, n_features), dtype=th.float64).clone())
        log_std = np.broadcast_to(np.asarray(log_std_init, dtype=np.float64), (self.action_dim,)).copy()
        if not np.all(np.isfinite(log_std)):
            raise ValueError(f"log_std_init must be finite, got {log_std_init}")
        log_std_tensor = th.as_tensor(log_std, dtype=th.float64)
        if learn_log_std:
            self.log_std = nn.Parameter(log_std_tensor)
        else:
            # A buffer, so that the std stays fixed after save/load (a frozen Parameter would not).
            self.register_buffer("log_std", log_std_tensor)
        self._cached_family: LinearGaussianFamily | None = None
        self.optimizer = self.optimizer_class(self.parameters(), lr=lr_schedule(1), **self.optimizer_kwargs)  # type: ignore[call-arg]

    def _get_constructor_parameters(self) -> dict[str, Any]:
        # Exactly the constructor's arguments, so that ``LinearPolicy.load`` can rebuild the policy.
        return dict(
            observation_space=self.observation_space,
            action_space=self.action_space,
            lr_schedule=self._dummy_schedule,
            use_sde=False,
            features=self.features,
            degree=self.degree,
            scale=self.scale,
            bias=self.bias,
            log_std_init=self.log_std_init,
            learn_log_std=self.learn_log_std,
            theta_init=self.theta_init,
            optimizer_class=self.optimizer_class,
            optimizer_kwargs=self.optimizer_kwargs,
        )

    # -- numpy views used by the algorithm -------------------------------------------------------------------

    def get_params(self) -> np.ndarray:
        """Flat mean parameters ``theta`` (float64 copy)."""
        return self.theta.detach().cpu().numpy().reshape(-1).copy()

    def set_params(self, theta: np.ndarray | list[float]) -> None:
        """
        Set the flat mean parameters.

        :param theta: ``action_dim * n_features`` finite values
        """
        values = np.asarray(theta, dtype=np.float64).reshape(-1)
        if values.shape[0] != self.theta.numel() or not np.all(np.isfinite(values)):
            raise ValueError(f"expected {self.theta.numel()} finite policy parameters, got {values.shape[0]}: {values}")
        with th.no_grad():
            self.theta.copy_(th.as_tensor(values.reshape(self.theta.shape), dtype=th.float64))

    def get_log_std(self) -> np.ndarray:
        return self.log_std.detach().cpu().numpy().copy()

    def density_family(self) -> LinearGaussianFamily:
        """Density family at the current std (scores include log-std terms when it is learned); built once per std."""
        log_std = self.get_log_std()
        cached = self._cached_family
        if cached is None or not np.array_equal(cached.log_std, log_std):
            cached = LinearGaussianFamily(self.feature_map, self.action_dim, log_std, self.learn_log_std)
            self._cached_family = cached
        return cached

    def set_gradient(self, gradient: np.ndarray) -> None:
        """
        Store ``-gradient`` in ``.grad`` so that a minimising torch optimizer takes an ascent step on J.

        :param gradient: estimate of ``dJ/d(theta, [log_std])``, size ``density_family().n_params``
        """
        gradient = np.asarray(gradient, dtype=np.float64)
        n_mean = self.theta.numel()
        self.theta.grad = -th.as_tensor(gradient[:n_mean].reshape(self.theta.shape), dtype=th.float64)
        if self.learn_log_std:
            assert isinstance(self.log_std, nn.Parameter)
            self.log_std.grad = -th.as_tensor(gradient[n_mean:], dtype=th.float64)

    # -- SB3 interface ------------------------------------------------------------------------------------------

    def _mean(self, observation: th.Tensor) -> th.Tensor:
        obs = observation.detach().cpu().numpy().astype(np.float64).reshape(-1, self.obs_dim)
        phi = th.as_tensor(self.feature_map(obs), dtype=th.float64, device=self.theta.device)
        return phi @ self.theta.T

    def forward(self, obs: th.Tensor, deterministic: bool = False) -> th.Tensor:
        return self._predict(obs, deterministic=deterministic)

    def _predict(self, observation: th.Tensor, deterministic: bool = False) -> th.Tensor:  # type: ignore[override]
        mean = self._mean(observation)
        actions = mean if deterministic else mean + th.exp(self.log_std) * th.randn_like(mean)
        return actions.to(self._action_dtype)
