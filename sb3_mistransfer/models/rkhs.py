"""
The ``"rkhs"`` model estimator: the MSE-aware target model of Proposition 4.2 (paper Section 4.2, Appendix C.8).

Objective (11), per modelled variable, over ``R`` trajectories simulated from the target mixture ``p_alpha`` under
the last model (representer points ``x_{r,t}``)::

    (1/R) sum_{r,t} [ k1 w_{r,t} sum_{j in src} alpha_j (f(x) - f_j(x))^2 + k2 (f(x) - fbar(x))^2 ] + lambda ||f||_K^2

with ``fbar`` the target GP's posterior mean, ``f_j`` the source models' means and ``w_{r,t}`` the prefix
importance weight from ``p_alpha`` to the current policy. Its minimiser is ``f*(x) = k(x)^T A`` with::

    (k1 alpha_src W K + k2 K + lambda R I) A = k1 W F_src + k2 Fbar,     F_src = sum_{j in src} alpha_j F_j

Differentiating (11) gives ``alpha_src = sum_{j in src} alpha_j`` in the first term (the paper prints
``alpha_tgt``). Constants (``coefficients="bound"``; Proposition 4.1 divided by ``d B^2 / sigma_P^2``, which
does not change the argmin once ``lambda`` is read in these units): ``k1 = u(alpha_0) / (2 n (1 - alpha_0))`` with
``u(alpha_0) = 8 / (27 alpha_0)`` (Theorem 4.2's bound for any ``C``), ``k2 = 4 alpha_tgt / alpha_0^2``.
They favour the bias term as soon as target data exist (``k1 / k2 ~ 1 / (27 n)``); ``coefficients="rebalanced"``
is the paper's cart-pole choice (Appendix D.2): equal at the first update, then ``k1`` decreasing as ``1 / n``.

The importance weight of the trajectory mixture is ``w_{r,t} = pi_theta(prefix) / sum_j (alpha_j / alpha_tgt)
pi_j(prefix)`` (the paper prints a product of per-step ratios, the weight of a per-step mixture policy). At most
``max_points`` representer points are kept (a uniform subset of the simulated steps; the objective's average is
rescaled accordingly), which bounds the cost of every evaluation of the model.
"""

from typing import TYPE_CHECKING, Any

import numpy as np
import scipy.linalg

from sb3_mistransfer.common.threads import single_threaded_blas
from sb3_mistransfer.common.transitions import TransitionModel
from sb3_mistransfer.models.gaussian_process import KernelParameters, squared_exponential
from sb3_mistransfer.models.gp import GPModelEstimator, GPTransitionModel, random_subset
from sb3_mistransfer.models.likelihoods import Likelihood
from sb3_mistransfer.models.simulation import Behaviour, initial_states, mixture_log_weights, mixture_rows, simulate

if TYPE_CHECKING:
    from sb3_mistransfer.buffer import TrajectoryBuffer

COEFFICIENTS = ("bound", "rebalanced")


def rkhs_coefficients(
    gram: np.ndarray,
    weights: np.ndarray,
    source_mean: np.ndarray,
    alpha_src: float,
    plugin_mean: np.ndarray,
    k1: float,
    k2: float,
    regularization: float,
    scale: float,
) -> np.ndarray:
    """
    Closed-form minimiser of ``scale * sum_i [k1 w_i sum_j alpha_j (f_i - F_ij)^2 + k2 (f_i - Fbar_i)^2]
    + lambda ||f||^2`` over ``f = K a`` (objective (11) with ``scale = 1 / R``).

    :param gram: ``(P, P)`` kernel matrix of the representer points
    :param weights: ``(P,)`` importance weights ``w_i >= 0``
    :param source_mean: ``(P, k)`` ``F_src = sum_j alpha_j F_j``
    :param alpha_src: ``sum_j alpha_j`` over the source components
    :param plugin_mean: ``(P, k)`` ``Fbar``
    :param k1: variance coefficient
    :param k2: bias coefficient
    :param regularization: ``lambda > 0``
    :param scale: weight of each point in the average (``1 / R``)
    :return: ``(P, k)`` coefficients ``A``
    """
    # (D K + lambda/scale I) A = b with D = diag(k1 alpha_src w + k2): where D > 0, A = (K + lambda/scale D^-1)^-1 D^-1 b;
    # a point with D = 0 has b = 0 and A = 0.
    diag = k1 * alpha_src * weights + k2
    rhs = k1 * weights[:, None] * source_mean + k2 * plugin_mean
    active = diag > 0
    coefficients = np.zeros_like(rhs)
    if not active.any():
        return coefficients
    ridge = regularization / scale
    system = gram[np.ix_(active, active)] + np.diag(ridge / diag[active])
    with single_threaded_blas():
        factor = scipy.linalg.cho_factor(system, lower=True)
        coefficients[active] = scipy.linalg.cho_solve(factor, rhs[active] / diag[active, None])
    return coefficients


def bound_coefficients(n: int, alpha_tgt: float, alpha_0: float) -> tuple[float, float]:
    """
    ``k1, k2`` of Proposition 4.1 divided by ``d B^2 / sigma_P^2``.

    :param n: number of trajectories
    :param alpha_tgt: share of target-task trajectories
    :param alpha_0: share of the current policy's batch (defensive component)
    :return: ``(k1, k2)``
    """
    if alpha_tgt == 0.0:
        return 1.0, 0.0  # no target data: only the variance term
    if alpha_0 == 0.0:
        return 0.0, 1.0  # unbounded bias coefficient
    k1 = 0.0 if alpha_0 >= 1.0 else (8.0 / (27.0 * alpha_0)) / (2.0 * n * (1.0 - alpha_0))
    return k1, 4.0 * alpha_tgt / alpha_0**2


class KernelExpansionModel(GPTransitionModel):
    """
    ``f*(x) = k(x)^T A`` for the modelled variables, in the target GP's likelihood (its fitted noise); the
    deterministic coordinates (for simulation) come from the target GP.

    :param points: ``(P, D)`` representer inputs
    :param coefficients: ``(P, k)``
    :param kernels: kernel hyper-parameters per modelled variable
    :param plugin: the target GP model (noise, deterministic coordinates)
    """

    def __init__(
        self, points: np.ndarray, coefficients: np.ndarray, kernels: list[KernelParameters], plugin: GPTransitionModel
    ) -> None:
        super().__init__(plugin.gp, plugin.likelihood.copy(), plugin.action_inputs)
        self.points = points
        self.coefficients = coefficients
        self.kernels = kernels
        self.plugin = plugin

    def predict_targets(self, obs: np.ndarray, actions: np.ndarray) -> np.ndarray:
        x = self.inputs(obs, actions)
        out = np.empty((x.shape[0], self.coefficients.shape[1]))
        remaining = list(range(len(self.kernels)))
        with single_threaded_blas():
            while remaining:  # variables with the same kernel share its evaluation
                kernel = self.kernels[remaining[0]]
                group = [k for k in remaining if self.kernels[k].same_kernel(kernel)]
                for start in range(0, x.shape[0], 1024):
                    chunk = slice(start, start + 1024)
                    block = squared_exponential(x[chunk], self.points, kernel.rho, kernel.lengthscales)
                    out[chunk, group] = block @ self.coefficients[:, group]
                remaining = [k for k in remaining if k not in group]
        return out

    def predict_auxiliary(self, obs: np.ndarray, actions: np.ndarray) -> np.ndarray:
        return self.plugin.predict_auxiliary(obs, actions)


class RKHSModelEstimator(GPModelEstimator):
    """
    MSE-aware target model (Proposition 4.2, corrected as in the module docstring).

    GP parameters as for ``"gp"`` (the target GP gives ``fbar`` and the noise), plus:

    :param n_sim: trajectories simulated from the last model for objective (11) (paper: 20 cart-pole, 50 minigolf)
    :param regularization: ``lambda > 0`` (in the units of the normalised objective)
    :param coefficients: ``"bound"`` (Proposition 4.1) or ``"rebalanced"`` (paper's cart-pole heuristic)
    :param max_points: at most this many representer points (default: ``max_gp_samples``)
    """

    def __init__(
        self,
        rho: float = 1.0,
        lengthscales: float | list[float] = 1.0,
        noise_std: float | list[float] | None = None,
        fit_hyperparameters: bool | str = False,
        max_gp_samples: int = 250,
        likelihood: str | Likelihood | None = None,
        predict_change: bool = True,
        stochastic_coordinates: list[int] | None = None,
        n_sim: int = 20,
        regularization: float = 1e-3,
        coefficients: str = "bound",
        max_points: int | None = None,
    ) -> None:
        super().__init__(
            rho,
            lengthscales,
            noise_std,
            fit_hyperparameters,
            max_gp_samples,
            likelihood,
            predict_change,
            stochastic_coordinates,
        )
        if isinstance(n_sim, bool) or not isinstance(n_sim, int | np.integer) or n_sim < 1:
            raise ValueError(f"n_sim must be a positive integer, got {n_sim!r}")
        if (
            isinstance(regularization, bool)
            or not isinstance(regularization, int | float)
            or not (np.isfinite(regularization) and regularization > 0)
        ):
            raise ValueError(f"regularization must be a positive number (lambda > 0), got {regularization!r}")
        if coefficients not in COEFFICIENTS:
            raise ValueError(f"unknown coefficients {coefficients!r}; expected one of {COEFFICIENTS}")
        if max_points is not None and (isinstance(max_points, bool) or not isinstance(max_points, int) or max_points < 1):
            raise ValueError(f"max_points must be a positive integer or None, got {max_points!r}")
        self.n_sim = int(n_sim)
        self.regularization = float(regularization)
        self.coefficients = coefficients
        self.max_points = int(max_points if max_points is not None else self.settings.max_gp_samples)
        self._reference_n: int | None = None
        self._solved_n = -1
        self.last_coefficients = (float("nan"), float("nan"))

    def _coefficients(self, n: int, alpha_tgt: float, alpha_0: float) -> tuple[float, float]:
        if self.coefficients == "bound" or alpha_tgt == 0.0:
            return bound_coefficients(n, alpha_tgt, alpha_0)
        if self._reference_n is None:
            self._reference_n = n
        return self._reference_n / n, 1.0

    def _simulation_model(self, buffer: "TrajectoryBuffer") -> TransitionModel:
        """The last hypothesised model (the plug-in GP at first, or a source model before any target data)."""
        if isinstance(self.model, KernelExpansionModel):
            return self.model
        if self.plugin.gp is not None:
            return self.plugin
        return buffer.tasks[1].model if len(buffer.tasks) > 1 else self.plugin

    def _mean_targets(self, model: TransitionModel, obs: np.ndarray, actions: np.ndarray) -> np.ndarray:
        if isinstance(model, GPTransitionModel) and model.likelihood.name == self.likelihood.name:
            return model.predict_targets(obs, actions)
        return self.likelihood.expected_targets(model, obs, actions, self.context.rng)

    def update(self, buffer: "TrajectoryBuffer") -> bool:
        self._fit_target_gp(buffer)
        if len(buffer) == 0 or len(buffer) == self._solved_n:
            return False
        comps = buffer.components
        n = len(buffer)
        sizes = buffer.component_sizes.astype(np.float64)
        target = [j for j, c in enumerate(comps) if c.task_index == 0]
        if not target and len(buffer.tasks) == 1:
            return False
        family, params = self.context.policy() if self.context.policy is not None else (comps[-1].family, comps[-1].params)
        current = Behaviour(family, np.asarray(params, dtype=np.float64))
        alpha_tgt = float(sizes[target].sum() / n) if target else 0.0
        same_policy = bool(target) and np.array_equal(comps[target[-1]].params, current.params)
        alpha_0 = float(sizes[target[-1]] / n) if same_policy else 0.0
        rng = self.context.rng
        # Trajectories of the target mixture p_alpha (of the current policy before any target batch).
        behaviours = [current] + [Behaviour(comps[j].family, comps[j].params) for j in target]
        rows = 1 + mixture_rows(sizes[target], self.n_sim, rng) if target else np.zeros(self.n_sim, dtype=np.int64)
        rollouts = simulate(
            self._simulation_model(buffer).sample,  # type: ignore[attr-defined]
            initial_states(buffer, self.n_sim, rng),
            behaviours,
            rows,
            buffer.horizon,
            rng,
            self.context.is_terminal,
        )
        log_w = mixture_log_weights(rollouts, current, [comps[j] for j in target]) if target else np.zeros(rollouts.mask.shape)
        n_valid = int(rollouts.mask.sum())
        pick = random_subset(n_valid, self.max_points, rng)
        obs, actions, _ = rollouts.valid()
        obs, actions = obs[pick], actions[pick]
        weights = np.exp(np.minimum(log_w[rollouts.mask][pick], 700.0))
        source_mean = np.zeros((pick.size, self.likelihood.n_modelled))
        alpha_src = 0.0
        task_of = np.array([c.task_index for c in comps])
        for k, task in enumerate(buffer.tasks):
            if k == 0:
                continue
            alpha_k = float(sizes[task_of == k].sum() / n)
            source_mean += alpha_k * self._mean_targets(task.model, obs, actions)
            alpha_src += alpha_k
        plugin_mean = self.plugin.predict_targets(obs, actions)
        k1, k2 = self._coefficients(n, alpha_tgt, alpha_0)
        self.last_coefficients = (k1, k2)
        points = self.plugin.inputs(obs, actions)
        kernels = self._kernels()
        scale = n_valid / (pick.size * self.n_sim)
        coefficients = np.empty_like(plugin_mean)
        for k, kernel in enumerate(kernels):
            gram = squared_exponential(points, points, kernel.rho, kernel.lengthscales)
            coefficients[:, k] = rkhs_coefficients(
                gram,
                weights,
                source_mean[:, k : k + 1],
                alpha_src,
                plugin_mean[:, k : k + 1],
                k1,
                k2,
                self.regularization,
                scale,
            )[:, 0]
        self.model = KernelExpansionModel(points, coefficients, kernels, self.plugin)
        self._solved_n = n
        return True

    def _kernels(self) -> list[KernelParameters]:
        k = self.likelihood.n_modelled
        if self.plugin.gp is not None and self.plugin.gp.parameters:
            return self.plugin.gp.parameters[:k]
        dim = self.context.obs_dim + self.context.action_dim
        scales = np.broadcast_to(np.asarray(self.settings.lengthscales, dtype=np.float64), (dim,)).copy()
        return [KernelParameters(float(self.settings.rho), scales, 1.0) for _ in range(k)]

    def diagnostics(self) -> dict[str, float]:
        return {**super().diagnostics(), "rkhs_k1": self.last_coefficients[0], "rkhs_k2": self.last_coefficients[1]}

    def config(self) -> dict[str, Any]:
        return {
            **super().config(),
            "n_sim": self.n_sim,
            "regularization": self.regularization,
            "coefficients": self.coefficients,
            "max_points": self.max_points,
        }


__all__ = ["COEFFICIENTS", "KernelExpansionModel", "RKHSModelEstimator", "bound_coefficients", "rkhs_coefficients"]
