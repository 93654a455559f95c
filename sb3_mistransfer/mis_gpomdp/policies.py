"""
Policies of MISGPOMDP, as SB3 ``BasePolicy`` subclasses: ``LinearPolicy`` (the paper's linear policies) and
``MlpPolicy`` (a neural network), each Gaussian for ``Box`` actions and categorical for ``Discrete`` ones.

A policy holds its parameters in torch (for the optimizer, ``predict`` and ``save``/``load``) and gives the
estimators its density, :meth:`DensityPolicy.density_family` (:mod:`sb3_mistransfer.common.distributions`), at its
flat parameters :meth:`DensityPolicy.get_params`; the estimators' gradient comes back through
:meth:`DensityPolicy.set_gradient`. A custom policy class works with MISGPOMDP when it implements these methods and
its density is registered with :func:`~sb3_mistransfer.common.distributions.register_policy_density` (so that
datasets of its behaviours can be read back).
"""

from abc import abstractmethod
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import Schedule
from torch import nn

from sb3_mistransfer.common.distributions import (
    PAPER_LOG_STD,
    CategoricalDensity,
    FeatureMap,
    GaussianDensity,
    LinearMap,
    OutputMap,
    PolicyDensity,
)
from sb3_mistransfer.common.networks import (
    DEFAULT_ACTIVATION,
    DEFAULT_NET_ARCH,
    MlpMap,
    activation_name,
    build_mlp,
    check_net_arch,
)


class DensityPolicy(BasePolicy):
    """
    A policy whose density the estimators evaluate (see the module docstring): Gaussian with a state-independent
    std for ``Box`` actions (flattened, as SB3's policies do), categorical for ``Discrete`` ones.

    :param observation_space: a ``Box`` observation space (flattened)
    :param action_space: a ``Box`` or ``Discrete`` action space
    :param lr_schedule: learning-rate schedule (the optimizer's initial learning rate is ``lr_schedule(1)``)
    :param use_sde: must be False (kept for SB3's policy constructor signature)
    :param log_std_init: initial log standard deviation of a Gaussian policy (default ``log sqrt(0.1)``, the
        paper's sigma^2 = 0.1); a float or one value per action dimension
    :param learn_log_std: learn the log-std along with ``theta`` (otherwise it is a fixed buffer)
    :param theta_init: flat initial parameters (default: the class's initialisation)
    :param optimizer_class: torch optimizer class (the algorithm takes *ascent* steps by negating the gradient)
    :param optimizer_kwargs: extra optimizer keyword arguments
    """

    log_std: th.Tensor
    #: the class name datasets record for behaviours of this policy
    policy_name: str = ""

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        lr_schedule: Schedule,
        use_sde: bool = False,
        log_std_init: float | list[float] = PAPER_LOG_STD,
        learn_log_std: bool = False,
        theta_init: list[float] | np.ndarray | None = None,
        optimizer_class: type[th.optim.Optimizer] = th.optim.SGD,
        optimizer_kwargs: dict[str, Any] | None = None,
    ) -> None:
        name = type(self).__name__
        if use_sde:
            raise ValueError(f"{name} does not support gSDE (use_sde=True)")
        if not isinstance(observation_space, spaces.Box) or int(np.prod(observation_space.shape)) < 1:
            raise ValueError(f"{name} needs a non-empty Box observation space, got {observation_space}")
        discrete = isinstance(action_space, spaces.Discrete)
        if not discrete and (not isinstance(action_space, spaces.Box) or int(np.prod(action_space.shape)) < 1):
            raise ValueError(f"{name} needs a non-empty Box or a Discrete action space, got {action_space}")
        super().__init__(
            observation_space,
            action_space,
            optimizer_class=optimizer_class,
            optimizer_kwargs=optimizer_kwargs,
            normalize_images=False,
            squash_output=False,
        )
        self.discrete = discrete
        self.n_actions = int(action_space.n) if discrete else 0  # type: ignore[attr-defined]
        self.obs_dim = int(np.prod(observation_space.shape))
        self.action_dim = 1 if discrete else int(np.prod(action_space.shape))  # type: ignore[arg-type]
        self.log_std_init = log_std_init
        self.learn_log_std = bool(learn_log_std) and not discrete
        self.theta_init = None if theta_init is None else [float(v) for v in np.asarray(theta_init).reshape(-1)]
        # predict() returns actions of the action space's dtype (float32 for most Box envs), as SB3's policies do
        self._action_dtype = th.as_tensor(np.zeros(0, dtype=action_space.dtype)).dtype
        self.output_map = self._build_output_map(self.n_actions if discrete else self.action_dim)
        self._build_parameters()
        if self.theta_init is not None:
            self.set_params(self._check_theta_init(self.theta_init))
        log_std = np.broadcast_to(np.asarray(log_std_init, dtype=np.float64), (self.action_dim,)).copy()
        if not np.all(np.isfinite(log_std)):
            raise ValueError(f"log_std_init must be finite, got {log_std_init}")
        log_std_tensor = th.as_tensor(log_std, dtype=th.float64)
        if self.learn_log_std:
            self.log_std = nn.Parameter(log_std_tensor)
        else:
            # A buffer, so that the std stays fixed after save/load (a frozen Parameter would not).
            self.register_buffer("log_std", log_std_tensor)
        self._cached_family: PolicyDensity | None = None
        self.optimizer = self.optimizer_class(self.parameters(), lr=lr_schedule(1), **self.optimizer_kwargs)  # type: ignore[call-arg]

    # -- what a subclass defines ------------------------------------------------------------------------------------

    @abstractmethod
    def _build_output_map(self, n_outputs: int) -> OutputMap:
        """The map ``theta -> outputs`` (means or logits) of the density."""

    @abstractmethod
    def _build_parameters(self) -> None:
        """Create the torch parameters ``theta`` (their initial values: the class's initialisation)."""

    @abstractmethod
    def theta_parameters(self) -> list[nn.Parameter]:
        """The parameters ``theta``, in the order of the flat vector (the output map's)."""

    @abstractmethod
    def _outputs(self, obs: th.Tensor) -> th.Tensor:
        """Outputs of a float64 batch ``(n, obs_dim)`` at the current parameters, in torch (for ``predict``)."""

    def _density_kwargs(self) -> dict[str, Any]:
        return {}

    # -- numpy views used by the algorithm -------------------------------------------------------------------

    def _check_theta_init(self, values: list[float]) -> np.ndarray:
        array = np.asarray(values, dtype=np.float64)
        if array.shape[0] != self.output_map.n_params or not np.all(np.isfinite(array)):
            raise ValueError(
                f"theta_init must hold {self.output_map.n_params} finite values ({self.output_map.describe()}), "
                f"got {len(values)}"
            )
        return array

    def get_params(self) -> np.ndarray:
        """Flat parameters ``theta`` (float64 copy; the log-std is apart)."""
        return th.cat([p.detach().reshape(-1) for p in self.theta_parameters()]).cpu().numpy().astype(np.float64)

    def set_params(self, theta: np.ndarray | list[float]) -> None:
        """
        :param theta: ``n_params`` finite values
        """
        values = np.asarray(theta, dtype=np.float64).reshape(-1)
        n = self.output_map.n_params
        if values.shape[0] != n or not np.all(np.isfinite(values)):
            raise ValueError(f"expected {n} finite policy parameters, got {values.shape[0]}: {values[:8]}")
        start = 0
        with th.no_grad():
            for parameter in self.theta_parameters():
                size = parameter.numel()
                parameter.copy_(th.as_tensor(values[start : start + size].reshape(parameter.shape), dtype=th.float64))
                start += size

    def get_log_std(self) -> np.ndarray:
        return self.log_std.detach().cpu().numpy().copy()

    def density_family(self) -> PolicyDensity:
        """The density at the current std (scores include log-std terms when it is learned); built once per std."""
        log_std = self.get_log_std()
        cached = self._cached_family
        if cached is None or (isinstance(cached, GaussianDensity) and not np.array_equal(cached.log_std, log_std)):
            if self.discrete:
                cached = CategoricalDensity(self.output_map, self.policy_name)
            else:
                cached = GaussianDensity(self.output_map, log_std, self.learn_log_std, self.policy_name)
            self._cached_family = cached
        return cached

    def set_gradient(self, gradient: np.ndarray) -> None:
        """
        Store ``-gradient`` in ``.grad`` so that a minimising torch optimizer takes an ascent step on J.

        :param gradient: estimate of ``dJ/d(theta, [log_std])``, size ``density_family().n_gradient``
        """
        gradient = np.asarray(gradient, dtype=np.float64).reshape(-1)
        start = 0
        for parameter in self.theta_parameters():
            size = parameter.numel()
            parameter.grad = -th.as_tensor(gradient[start : start + size].reshape(parameter.shape), dtype=th.float64)
            start += size
        if self.learn_log_std:
            assert isinstance(self.log_std, nn.Parameter)
            self.log_std.grad = -th.as_tensor(gradient[start:], dtype=th.float64)

    # -- SB3 interface ------------------------------------------------------------------------------------------

    def forward(self, obs: th.Tensor, deterministic: bool = False) -> th.Tensor:
        return self._predict(obs, deterministic=deterministic)

    def _predict(self, observation: th.Tensor, deterministic: bool = False) -> th.Tensor:  # type: ignore[override]
        obs = observation.detach().to(th.float64).reshape(-1, self.obs_dim)
        outputs = self._outputs(obs)
        if self.discrete:
            indices = outputs.argmax(dim=-1) if deterministic else th.multinomial(th.softmax(outputs, dim=-1), 1)[:, 0]
            return indices.to(self._action_dtype)
        actions = outputs if deterministic else outputs + th.exp(self.log_std) * th.randn_like(outputs)
        return actions.to(self._action_dtype)

    def _base_constructor_parameters(self) -> dict[str, Any]:
        return dict(
            observation_space=self.observation_space,
            action_space=self.action_space,
            lr_schedule=self._dummy_schedule,
            use_sde=False,
            log_std_init=self.log_std_init,
            learn_log_std=self.learn_log_std,
            theta_init=self.theta_init,
            optimizer_class=self.optimizer_class,
            optimizer_kwargs=self.optimizer_kwargs,
        )


class LinearPolicy(DensityPolicy):
    """
    Linear policy on features ``phi(s)``: ``a ~ N(Theta phi(s), diag(sigma^2))`` (``Box`` actions, the paper's) or
    ``a ~ softmax(Theta phi(s))`` (``Discrete``), in float64.

    ``Theta`` (``n_outputs x n_features``, flattened row-major) is ``theta``; the std is fixed at
    ``exp(log_std_init)`` unless ``learn_log_std=True``. Densities and scores are closed forms in numpy.

    :param features: ``"identity"`` or ``"polynomial"``
    :param degree: degree of the polynomial features
    :param scale: observations are divided by ``scale`` before the features are taken
    :param bias: add a constant feature
    :param theta_init: flat initial parameters (default zeros)
    :param kwargs: see :class:`DensityPolicy`
    """

    policy_name = "LinearPolicy"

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
        **kwargs: Any,
    ) -> None:
        self.features, self.degree, self.scale, self.bias = features, degree, scale, bias
        super().__init__(observation_space, action_space, lr_schedule, use_sde, **kwargs)

    def _build_output_map(self, n_outputs: int) -> OutputMap:
        self.feature_map = FeatureMap(self.features, self.obs_dim, degree=self.degree, scale=self.scale, bias=self.bias)
        return LinearMap(self.feature_map, n_outputs)

    def _build_parameters(self) -> None:
        n_outputs = self.output_map.n_outputs
        self.theta = nn.Parameter(th.zeros((n_outputs, self.feature_map.n_features), dtype=th.float64))

    def theta_parameters(self) -> list[nn.Parameter]:
        return [self.theta]

    def _outputs(self, obs: th.Tensor) -> th.Tensor:
        phi = th.as_tensor(self.feature_map(obs.cpu().numpy()), dtype=th.float64, device=self.theta.device)
        return phi @ self.theta.T

    def _get_constructor_parameters(self) -> dict[str, Any]:
        # Exactly the constructor's arguments, so that ``LinearPolicy.load`` can rebuild the policy.
        return dict(
            **self._base_constructor_parameters(), features=self.features, degree=self.degree, scale=self.scale, bias=self.bias
        )


class MlpPolicy(DensityPolicy):
    """
    Neural policy following SB3's conventions: an MLP ``net_arch`` of ``activation_fn`` from the flattened
    observation to the action means (``Box``: ``a ~ N(f_theta(s), diag(sigma^2))``, state-independent std, fixed
    or learned) or to the action logits (``Discrete``), in float64. ``theta`` is the network's parameters flattened
    in the module's order; initialised orthogonally as SB3 does (gain ``sqrt(2)`` on the hidden layers, 0.01 on the
    output layer, biases 0) unless ``ortho_init=False`` (PyTorch's default initialisation).

    Unlike SB3's ``MlpPolicy`` (std 1, learned), the std defaults to the paper's fixed ``sigma^2 = 0.1``.

    :param net_arch: hidden layer sizes (default ``[64, 64]``; SB3's ``dict(pi=[...])`` form is read too)
    :param activation_fn: activation, a torch class (``torch.nn.Tanh``, the default) or its name (``"tanh"``)
    :param ortho_init: orthogonal initialisation
    :param kwargs: see :class:`DensityPolicy`
    """

    policy_name = "MlpPolicy"

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        lr_schedule: Schedule,
        use_sde: bool = False,
        net_arch: list[int] | dict[str, list[int]] | None = None,
        activation_fn: type[nn.Module] | str = nn.Tanh,
        ortho_init: bool = True,
        **kwargs: Any,
    ) -> None:
        self.net_arch = list(check_net_arch(DEFAULT_NET_ARCH if net_arch is None else net_arch))
        self.activation_fn = activation_fn
        self.activation = activation_name(activation_fn)
        self.ortho_init = bool(ortho_init)
        super().__init__(observation_space, action_space, lr_schedule, use_sde, **kwargs)

    def _build_output_map(self, n_outputs: int) -> OutputMap:
        return MlpMap(self.obs_dim, n_outputs, self.net_arch, self.activation)

    def _build_parameters(self) -> None:
        self.mean_net = build_mlp(self.obs_dim, self.output_map.n_outputs, self.net_arch, self.activation)
        if self.ortho_init:
            linear = [m for m in self.mean_net if isinstance(m, nn.Linear)]
            for k, layer in enumerate(linear):
                nn.init.orthogonal_(layer.weight, gain=0.01 if k == len(linear) - 1 else float(np.sqrt(2.0)))
                nn.init.zeros_(layer.bias)

    def theta_parameters(self) -> list[nn.Parameter]:
        return list(self.mean_net.parameters())

    def _outputs(self, obs: th.Tensor) -> th.Tensor:
        return self.mean_net(obs.to(next(self.mean_net.parameters()).device))

    def _get_constructor_parameters(self) -> dict[str, Any]:
        return dict(
            **self._base_constructor_parameters(),
            net_arch=self.net_arch,
            activation_fn=self.activation_fn,
            ortho_init=self.ortho_init,
        )


__all__ = ["DEFAULT_ACTIVATION", "DEFAULT_NET_ARCH", "DensityPolicy", "LinearPolicy", "MlpPolicy"]
