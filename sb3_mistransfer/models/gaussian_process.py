"""
Gaussian-process regression with squared-exponential kernels, in numpy/scipy (float64, no extra dependency).

One independent GP per output on shared inputs (the paper's "conditionally independent GPs for each dimension"),
zero prior mean, kernel ``k(x, x') = rho^2 exp(-(x - x')^T Lambda^{-1} (x - x') / 2)`` with
``Lambda = diag(lengthscales^2)`` (paper, eq. 27). Posterior mean ``m(x) = k(x)^T (K + s^2 I)^{-1} y``.

- With fixed kernel hyper-parameters the Gram matrix is decomposed once, ``K = Q diag(e) Q^T``, and shared by the
  outputs: the noise variance ``s^2`` of each output is then fitted by maximising the marginal likelihood in one
  dimension, an ``O(n)`` function of ``s^2`` given ``Q^T y``; the leave-one-out predictions come for free.
- ``fit_hyperparameters=True`` maximises the marginal likelihood over ``(rho, lengthscales, s)`` per output
  (L-BFGS-B with the analytic gradient, one Cholesky factorisation per evaluation).

Predictions are chunked so that memory stays bounded for any number of query points.
"""

from dataclasses import dataclass

import numpy as np
import scipy.linalg
import scipy.optimize

from sb3_mistransfer.common.threads import single_threaded_blas

_LOG_2PI = float(np.log(2.0 * np.pi))
_CHUNK = 1024  # query rows per kernel block: small blocks stay in cache


def squared_exponential(x: np.ndarray, z: np.ndarray, rho: float, lengthscales: np.ndarray) -> np.ndarray:
    """
    :param x: ``(n, D)`` inputs
    :param z: ``(m, D)`` inputs
    :param rho: signal std
    :param lengthscales: ``(D,)`` length-scales (``Lambda = diag(lengthscales^2)``)
    :return: ``(n, m)`` kernel matrix
    """
    xs, zs = x / lengthscales, z / lengthscales
    # exp(x.z - |x|^2/2 - |z|^2/2 + log rho^2): one matrix product and one exp over the (n, m) array.
    exponent = xs @ zs.T
    exponent += 2.0 * np.log(rho) - 0.5 * np.sum(zs**2, axis=1)[None, :]
    exponent -= 0.5 * np.sum(xs**2, axis=1)[:, None]
    np.minimum(exponent, 2.0 * np.log(rho), out=exponent)  # round-off can only push it above its maximum
    return np.exp(exponent, out=exponent)


@dataclass
class KernelParameters:
    """Hyper-parameters of one output's GP."""

    rho: float
    lengthscales: np.ndarray
    noise_var: float

    def same_kernel(self, other: "KernelParameters") -> bool:
        return self.rho == other.rho and np.array_equal(self.lengthscales, other.lengthscales)


def _noise_bounds(y: np.ndarray) -> tuple[float, float]:
    scale = max(float(np.mean(y**2)), 1e-24)
    return np.log(1e-12 * scale), np.log(10.0 * scale)


def fit_noise_variance(eigenvalues: np.ndarray, projected: np.ndarray, y: np.ndarray) -> float:
    """
    Marginal-likelihood noise variance of one output given the Gram matrix's eigen-decomposition.

    :param eigenvalues: ``(n,)`` eigenvalues of ``K`` (clipped at 0)
    :param projected: ``(n,)`` ``Q^T y``
    :param y: ``(n,)`` targets (for the search bounds)
    :return: ``s^2``
    """

    def negative_log_likelihood(log_var: float) -> float:
        total = eigenvalues + np.exp(log_var)
        return float(0.5 * np.sum(projected**2 / total) + 0.5 * np.sum(np.log(total)))

    low, high = _noise_bounds(y)
    result = scipy.optimize.minimize_scalar(negative_log_likelihood, bounds=(low, high), method="bounded")
    return float(np.exp(result.x))


def negative_log_marginal_likelihood(
    log_params: np.ndarray, x: np.ndarray, y: np.ndarray, fixed_noise_var: float | None
) -> tuple[float, np.ndarray]:
    """
    ``-log p(y | x)`` of a zero-mean GP and its gradient in ``(log rho, log lengthscales, [log s])``.

    :param log_params: ``(2 + D,)`` or ``(1 + D,)`` when the noise is fixed
    :param x: ``(n, D)`` inputs
    :param y: ``(n,)`` targets
    :param fixed_noise_var: the noise variance, or ``None`` when it is the last parameter
    :return: value and gradient
    """
    n, dim = x.shape
    rho = float(np.exp(log_params[0]))
    lengthscales = np.exp(log_params[1 : 1 + dim])
    noise_var = float(np.exp(2.0 * log_params[1 + dim])) if fixed_noise_var is None else fixed_noise_var
    kernel = squared_exponential(x, x, rho, lengthscales)
    # A relative jitter keeps the factorisation defined where a near-constant kernel meets a tiny noise.
    covariance = kernel + (noise_var + 1e-10 * rho**2) * np.eye(n)
    try:
        factor = scipy.linalg.cho_factor(covariance, lower=True)
    except np.linalg.LinAlgError:
        return 1e300, np.zeros_like(log_params)
    alpha = scipy.linalg.cho_solve(factor, y)
    value = 0.5 * float(y @ alpha) + float(np.sum(np.log(np.diag(factor[0])))) + 0.5 * n * _LOG_2PI
    # d(-log p)/d theta = -0.5 tr((alpha alpha^T - K^-1) dK/dtheta)
    inner = np.outer(alpha, alpha) - scipy.linalg.cho_solve(factor, np.eye(n))
    gradient = np.empty_like(log_params)
    gradient[0] = -0.5 * np.sum(inner * (2.0 * kernel))
    for d in range(dim):
        scaled = (x[:, d : d + 1] - x[:, d : d + 1].T) ** 2 / lengthscales[d] ** 2
        gradient[1 + d] = -0.5 * np.sum(inner * kernel * scaled)
    if fixed_noise_var is None:
        gradient[1 + dim] = -0.5 * np.trace(inner) * 2.0 * noise_var
    return value, gradient


class GaussianProcess:
    """
    Independent zero-mean GP regressions of ``k`` outputs on shared inputs.

    :param rho: initial / fixed signal std (scalar or one per output)
    :param lengthscales: initial / fixed length-scales (scalar, ``(D,)`` or ``(k, D)``)
    :param noise_var: fixed noise variance per output (``None`` entries, or ``None``: fitted by marginal likelihood)
    :param fit_hyperparameters: maximise the marginal likelihood over ``rho`` and the length-scales too
    """

    def __init__(
        self,
        rho: float | np.ndarray = 1.0,
        lengthscales: float | np.ndarray = 1.0,
        noise_var: list[float | None] | None = None,
        fit_hyperparameters: bool = False,
    ) -> None:
        self.rho = rho
        self.lengthscales = lengthscales
        self.noise_var = noise_var
        self.fit_hyperparameters = fit_hyperparameters
        self.parameters: list[KernelParameters] = []
        self.inputs = np.zeros((0, 0))
        self.alpha = np.zeros((0, 0))
        self.loo_mean = np.zeros((0, 0))

    def initial_parameters(self, dim: int, n_outputs: int) -> list[KernelParameters]:
        """:return: the hyper-parameters before any fit (as given to the constructor)."""
        rho = np.broadcast_to(np.asarray(self.rho, dtype=np.float64), (n_outputs,))
        scales = np.asarray(self.lengthscales, dtype=np.float64)
        scales = np.broadcast_to(scales if scales.ndim == 2 else np.broadcast_to(scales, (dim,)), (n_outputs, dim))
        return [KernelParameters(float(rho[k]), scales[k].copy(), 1.0) for k in range(n_outputs)]

    def fixed_noise(self, k: int) -> float | None:
        return None if self.noise_var is None else self.noise_var[k]

    def fit(self, x: np.ndarray, y: np.ndarray, parameters: list[KernelParameters] | None = None) -> "GaussianProcess":
        """
        :param x: ``(n, D)`` inputs
        :param y: ``(n, k)`` targets
        :param parameters: kernel hyper-parameters to start from (or keep, without ``fit_hyperparameters``)
        :return: self
        """
        with single_threaded_blas():
            return self._fit(x, y, parameters)

    def _fit(self, x: np.ndarray, y: np.ndarray, parameters: list[KernelParameters] | None) -> "GaussianProcess":
        x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
        n, dim = x.shape
        params = [
            KernelParameters(p.rho, p.lengthscales.copy(), p.noise_var)
            for p in (parameters or self.initial_parameters(dim, y.shape[1]))
        ]
        if self.fit_hyperparameters and n > 1:
            params = [self._optimise(x, y[:, k], params[k], self.fixed_noise(k)) for k in range(y.shape[1])]
        self.inputs = x
        self.alpha = np.empty_like(y)
        self.loo_mean = np.empty_like(y)
        done = [False] * y.shape[1]
        for k in range(y.shape[1]):
            if done[k]:
                continue
            group = [j for j in range(y.shape[1]) if not done[j] and params[j].same_kernel(params[k])]
            kernel = squared_exponential(x, x, params[k].rho, params[k].lengthscales)
            eigenvalues, vectors = np.linalg.eigh(kernel)
            eigenvalues = np.maximum(eigenvalues, 0.0)
            projected = vectors.T @ y[:, group]
            for column, j in enumerate(group):
                fixed = self.fixed_noise(j)
                if fixed is not None:
                    noise_var = fixed
                elif self.fit_hyperparameters and n > 1:
                    noise_var = params[j].noise_var
                else:
                    noise_var = fit_noise_variance(eigenvalues, projected[:, column], y[:, j])
                inverse_diag = 1.0 / (eigenvalues + noise_var)
                self.alpha[:, j] = vectors @ (projected[:, column] * inverse_diag)
                # Leave-one-out mean: y_i - [K^-1 y]_i / [K^-1]_ii (Rasmussen & Williams, eq. 5.12).
                precision_diag = (vectors**2) @ inverse_diag
                self.loo_mean[:, j] = y[:, j] - self.alpha[:, j] / precision_diag
                params[j].noise_var = float(noise_var)
                done[j] = True
        self.parameters = params
        return self

    def _optimise(
        self, x: np.ndarray, y: np.ndarray, start: KernelParameters, fixed_noise_var: float | None
    ) -> KernelParameters:
        dim = x.shape[1]
        spread = np.maximum(np.std(x, axis=0), 1e-6)
        y_scale = max(float(np.std(y)), 1e-6)
        log_start = [np.log(start.rho), *np.log(start.lengthscales)]
        bounds = [(np.log(1e-3 * y_scale), np.log(1e3 * y_scale))] + [(np.log(1e-3 * s), np.log(1e3 * s)) for s in spread]
        if fixed_noise_var is None:
            log_start.append(0.5 * np.log(max(start.noise_var, 1e-4 * y_scale**2)))
            bounds.append((np.log(1e-4 * y_scale), np.log(10.0 * y_scale)))
        x0 = np.clip(np.array(log_start), [b[0] for b in bounds], [b[1] for b in bounds])
        result = scipy.optimize.minimize(
            negative_log_marginal_likelihood,
            x0,
            args=(x, y, fixed_noise_var),
            jac=True,
            method="L-BFGS-B",
            bounds=bounds,
            options={"maxiter": 100},
        )
        best = result.x if result.fun < 1e300 else x0
        noise_var = float(np.exp(2.0 * best[1 + dim])) if fixed_noise_var is None else fixed_noise_var
        return KernelParameters(float(np.exp(best[0])), np.exp(best[1 : 1 + dim]), noise_var)

    @property
    def is_fitted(self) -> bool:
        return self.inputs.shape[0] > 0

    @property
    def noise_variances(self) -> np.ndarray:
        return np.array([p.noise_var for p in self.parameters])

    def predict(self, x: np.ndarray, outputs: list[int] | None = None) -> np.ndarray:
        """
        Posterior means (chunked over the queries).

        :param x: ``(m, D)`` query inputs
        :param outputs: output indices (default all)
        :return: ``(m, len(outputs))``
        """
        outputs = list(range(self.alpha.shape[1])) if outputs is None else list(outputs)
        x = np.asarray(x, dtype=np.float64)
        mean = np.zeros((x.shape[0], len(outputs)))
        if not self.is_fitted or x.shape[0] == 0:
            return mean
        with single_threaded_blas():
            self._predict_into(mean, x, outputs)
        return mean

    def _predict_into(self, mean: np.ndarray, x: np.ndarray, outputs: list[int]) -> None:
        remaining = list(range(len(outputs)))
        while remaining:
            first = self.parameters[outputs[remaining[0]]]
            group = [c for c in remaining if self.parameters[outputs[c]].same_kernel(first)]
            weights = self.alpha[:, [outputs[c] for c in group]]
            for start in range(0, x.shape[0], _CHUNK):
                chunk = slice(start, start + _CHUNK)
                mean[chunk, group] = squared_exponential(x[chunk], self.inputs, first.rho, first.lengthscales) @ weights
            remaining = [c for c in remaining if c not in group]


__all__ = [
    "GaussianProcess",
    "KernelParameters",
    "fit_noise_variance",
    "negative_log_marginal_likelihood",
    "squared_exponential",
]
