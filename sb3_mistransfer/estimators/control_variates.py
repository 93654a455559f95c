"""
Regression control variates for MIS estimators (Section 3.3, eq. 8) and their per-decision version.

The control variates are the mixture components, ``psi_g = q_g / q_alpha - 1`` (one column per component or per
group of components: any mixture of proposals integrates to one, so every group gives a zero-mean column under
``q_alpha``), and the baseline ``w g_d`` whose mean is zero too. Per gradient coordinate the estimate is
``mean(y - X beta)`` with ``beta`` from least squares of ``y`` on ``X``.

Fitting ``beta`` on the data it is applied to ("insample", the authors' code) biases the estimate towards zero
for small datasets; "crossfit" fits ``beta`` on the other folds and averages held-out residuals per component,
weighted by ``alpha_j = n_j / n``, so that the control variates keep mean exactly zero and the estimate stays
unbiased. Folds are stratified by component: fold = (index of the trajectory within its component) mod K.
"""

from typing import Literal

import numpy as np

CVFit = Literal["crossfit", "insample"]

# Singular values below this fraction of the largest (after scaling columns to unit norm) count as zero: such
# directions carry no usable regressor, and keeping them would fit rounding noise.
_RELATIVE_RANK_TOLERANCE = 1e-10


def component_folds(component: np.ndarray, n_folds: int) -> np.ndarray:
    """
    Fold index of every trajectory: its index within its component (in data order) modulo ``n_folds``.

    :param component: component index of each trajectory ``(n,)``
    :param n_folds: number of folds
    :return: fold index ``(n,)``
    """
    component = np.asarray(component)
    order = np.argsort(component, kind="stable")  # rows of each component together, in data order
    ordered = component[order]
    starts = np.flatnonzero(np.r_[True, ordered[1:] != ordered[:-1]])  # first position of each component
    position = np.arange(component.shape[0]) - np.repeat(starts, np.diff(np.r_[starts, component.shape[0]]))
    folds = np.empty(component.shape[0], dtype=np.int64)
    folds[order] = position % n_folds
    return folds


def effective_folds(component: np.ndarray, n_folds: int) -> int:
    """
    Number of folds actually used: every fold must hold every component, so at most the smallest component size.

    :param component: component index of each trajectory ``(n,)``
    :param n_folds: requested number of folds (>= 2)
    :return: ``min(n_folds, min_j n_j)``
    :raises ValueError: when some component has fewer than 2 trajectories (cross-fitting impossible)
    """
    if n_folds < 2:
        raise ValueError(f"cv_folds must be at least 2 for cross-fitting, got {n_folds}")
    counts = np.unique(np.asarray(component), return_counts=True)[1]
    smallest = int(counts.min()) if counts.size else 0
    if smallest < 2:
        raise ValueError(
            "cross-fitted control variates need at least 2 trajectories in every component (each fold must hold "
            f"every component), but a component has {smallest}; collect more episodes per component "
            "(n_min >= 2, episodes_per_pair >= 2) or use cv_fit='insample'"
        )
    return min(n_folds, smallest)


def _qr_factor(targets: np.ndarray, design: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """
    Compress a block of rows of many least-squares problems without changing their solutions.

    With ``X = Q R`` (thin QR), ``||y - X b||^2 = ||Q^T y - R b||^2 + const``, so stacking ``(R, Q^T y)`` of several
    row blocks gives a tiny problem with the same solution set as the stacked rows: cross-fitting then costs one
    QR per fold instead of one full-size solve per held-out fold.

    :param targets: ``(B, m)``
    :param design: ``(B, m, p)``
    :return: ``R (B, k, p)``, ``Q^T y (B, k)`` with ``k = min(m, p)``, and squared column norms ``(B, p)``
    """
    q, r = np.linalg.qr(design)
    return r, np.einsum("bmk,bm->bk", q, targets), np.einsum("bmp,bmp->bp", design, design)


def _solve_factored(factors: list[np.ndarray], projected: list[np.ndarray], squared_norms: np.ndarray) -> np.ndarray:
    """
    Minimum-norm least-squares coefficients (in unit-norm column scaling) of problems given by stacked QR blocks.

    :param factors: ``R`` blocks ``(B, k_i, p)``
    :param projected: matching ``Q^T y`` blocks ``(B, k_i)``
    :param squared_norms: squared column norms of the full design ``(B, p)``
    :return: coefficients ``(B, p)``
    """
    norms = np.sqrt(squared_norms)
    scale = np.where(norms > 0, 1.0 / np.where(norms > 0, norms, 1.0), 0.0)
    stacked = np.concatenate(factors, axis=1) * scale[:, None, :]
    pinv = np.linalg.pinv(stacked, rtol=_RELATIVE_RANK_TOLERANCE)
    return np.einsum("bpk,bk->bp", pinv, np.concatenate(projected, axis=1)) * scale


def _least_squares(targets: np.ndarray, design: np.ndarray) -> np.ndarray:
    """Minimum-norm least-squares coefficients of many problems: targets ``(B, n)``, design ``(B, n, p)``."""
    r, projected, squared = _qr_factor(targets, design)
    return _solve_factored([r], [projected], squared)


def drop_dependent_column(cv_columns: np.ndarray, alpha_groups: np.ndarray) -> np.ndarray:
    # sum_g alpha_g psi_g == 0 exactly: drop the column of the largest group to remove the collinearity before
    # the solver sees it (least-squares residuals do not depend on which one is dropped). With one group, psi == 0.
    if cv_columns.shape[-1] != alpha_groups.shape[0]:
        raise ValueError(f"{cv_columns.shape[-1]} control-variate columns but {alpha_groups.shape[0]} group proportions")
    if alpha_groups.shape[0] == 0:
        return cv_columns
    keep = np.ones(cv_columns.shape[-1], dtype=bool)
    keep[int(np.argmax(alpha_groups))] = False
    return cv_columns[..., keep]


def _held_out_means(residuals: np.ndarray, component: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """Per-component means of residuals ``(..., m)`` recombined with ``alpha_j`` (the mixture q_alpha): ``(...)``."""
    n_components = alpha.shape[0]
    counts = np.bincount(component, minlength=n_components)
    present = np.flatnonzero(counts > 0)
    sums = np.stack([residuals[..., component == j].sum(axis=-1) for j in present], axis=-1)
    return (sums / counts[present]) @ alpha[present]


def fit_residuals(
    targets: np.ndarray,
    design: np.ndarray,
    component: np.ndarray,
    alpha: np.ndarray,
    fit: CVFit = "crossfit",
    n_folds: int = 5,
) -> tuple[np.ndarray, np.ndarray]:
    """
    Control-variate estimates ``mean(y - X beta)`` of many regression problems sharing the same trajectories, and
    each trajectory's residual (held out from the fit of its ``beta`` when cross-fitted).

    :param targets: ``(B, n)`` one row per problem
    :param design: ``(B, n, p)`` control variates of each problem
    :param component: component index per trajectory ``(n,)`` (0..M-1)
    :param alpha: component proportions ``(M,)`` (n_j / n)
    :param fit: ``"crossfit"`` (unbiased) or ``"insample"``
    :param n_folds: requested folds for cross-fitting
    :return: ``(B,)`` estimates and ``(B, n)`` residuals
    """
    n = targets.shape[1]
    if n == 0:
        raise ValueError("cannot estimate a gradient from zero trajectories")
    if fit == "insample":
        beta = _least_squares(targets, design)
        residuals = targets - np.einsum("bnp,bp->bn", design, beta)
        return np.mean(residuals, axis=1), residuals
    if fit != "crossfit":
        raise ValueError(f"unknown cv_fit {fit!r}; expected 'crossfit' or 'insample'")
    folds_used = effective_folds(component, n_folds)
    folds = component_folds(component, folds_used)
    estimate = np.zeros(targets.shape[0])
    residuals = np.empty_like(targets)
    blocks = [_qr_factor(targets[:, folds == fold], design[:, folds == fold]) for fold in range(folds_used)]
    for fold in range(folds_used):
        held_out = folds == fold
        train_blocks = [block for other, block in enumerate(blocks) if other != fold]
        squared_norms = np.sum([b[2] for b in train_blocks], axis=0)
        beta = _solve_factored([b[0] for b in train_blocks], [b[1] for b in train_blocks], squared_norms)
        held_residuals = targets[:, held_out] - np.einsum("bnp,bp->bn", design[:, held_out], beta)
        residuals[:, held_out] = held_residuals
        estimate += _held_out_means(held_residuals, component[held_out], alpha)
    return estimate / folds_used, residuals


def fit_residual_means(
    targets: np.ndarray,
    design: np.ndarray,
    component: np.ndarray,
    alpha: np.ndarray,
    fit: CVFit = "crossfit",
    n_folds: int = 5,
) -> np.ndarray:
    """
    Control-variate estimates ``mean(y - X beta)`` of many regression problems (:func:`fit_residuals`).

    :param targets: ``(B, n)`` one row per problem
    :param design: ``(B, n, p)`` control variates of each problem
    :param component: component index per trajectory ``(n,)`` (0..M-1)
    :param alpha: component proportions ``(M,)`` (n_j / n)
    :param fit: ``"crossfit"`` (unbiased) or ``"insample"``
    :param n_folds: requested folds for cross-fitting
    :return: ``(B,)`` estimates
    """
    return fit_residuals(targets, design, component, alpha, fit, n_folds)[0]


#: below this many problems per block of shared columns, the general solver is faster (measured: 0.4x at one, 0.9x
#: at two, 1.2-1.8x at four problems; ``benchmarks/dense_control_variates.py``)
SHARED_DESIGN_MIN_PROBLEMS = 3


class ControlVariateProjection:
    """
    The shared control-variate columns of ``B`` blocks of regression problems, projected out once per split (fold):
    every problem of block ``b`` regresses its target on ``[shared[b], own]`` with its own last column, so the
    pseudo-inverse of ``shared[b]`` on each split's fitting rows serves all of them (Frisch-Waugh-Lovell). The
    mixture control variates do not depend on the policy, so one projection serves every estimate on the same data
    (the gradient's problems, the return estimate's, the trust bound's candidates). The coefficients are the
    minimum-norm least-squares solutions (columns scaled to unit norm on the fitting rows, singular values below
    ``1e-10`` of the largest dropped, as ``np.linalg.pinv``).

    The rows are cut into their folds, each factored once (``psi_f = Q_f R_f``): the fitting rows of a split are
    ``diag(Q_f) [R_f]``, so the SVD of the small stacked ``[R_f] D = U S V^T`` (``D`` the unit-norm scaling) gives
    theirs, with the orthonormal basis ``diag(Q_f) U``. A problem's column ``z`` then enters only through
    ``z_f Q_f`` and the norm of its part outside ``span(Q_f)``, computed once per fold for every split.

    :param shared: ``(B, n, K)`` the shared columns of each block
    :param component: component index per trajectory ``(n,)``
    :param alpha: component proportions ``(M,)``
    :param fit: ``"crossfit"`` (coefficients fitted on the other folds, held-out residuals) or ``"insample"``
    :param n_folds: requested folds for cross-fitting
    """

    def __init__(
        self, shared: np.ndarray, component: np.ndarray, alpha: np.ndarray, fit: CVFit = "crossfit", n_folds: int = 5
    ) -> None:
        n = shared.shape[1]
        if n == 0:
            raise ValueError("cannot estimate a gradient from zero trajectories")
        if fit == "insample":
            folds, folds_used = np.zeros(n, dtype=np.int64), 1
        elif fit == "crossfit":
            folds_used = effective_folds(component, n_folds)
            folds = component_folds(component, folds_used)
        else:
            raise ValueError(f"unknown cv_fit {fit!r}; expected 'crossfit' or 'insample'")
        self.n, self.alpha = n, alpha
        component = np.asarray(component)
        self.folds = [_Fold(shared, np.flatnonzero(folds == fold), component, alpha) for fold in range(folds_used)]
        if fit == "insample":
            self.splits = [_Split(self.folds, [0], 0)]
        else:
            self.splits = [_Split(self.folds, [f for f in range(folds_used) if f != held], held) for held in range(folds_used)]

    def residuals(self, targets: np.ndarray, own: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """
        :param targets: ``(B, E, n)`` the targets of ``E`` problems per block
        :param own: ``(B, E, n)`` each problem's own column
        :return: ``(B, E)`` estimates ``mean(y - X beta)`` (held-out residuals per component recombined with
            ``alpha`` and averaged over the folds) and ``(B, E, n)`` each trajectory's (held-out) residual
        """
        estimate = np.zeros(targets.shape[:2])
        residuals = np.empty_like(targets)
        parts = [fold.parts(targets, own) for fold in self.folds]
        for split in self.splits:
            held = split.residuals(parts)
            residuals[:, :, self.folds[split.held].rows] = held
            estimate += held @ self.folds[split.held].row_weights
        return estimate / len(self.splits), residuals

    def residual_means(self, targets: np.ndarray, own: np.ndarray) -> np.ndarray:
        """:return: the ``(B, E)`` estimates of :meth:`residuals`"""
        estimate = np.zeros(targets.shape[:2])
        parts = [fold.parts(targets, own) for fold in self.folds]
        for split in self.splits:
            estimate += split.residuals(parts) @ self.folds[split.held].row_weights
        return estimate / len(self.splits)


class _FoldParts:
    """
    A problem's targets ``y`` and own columns ``z`` on one fold: their coordinates in the fold's ``Q`` and the
    products of their parts outside ``span(Q)`` (each computed as an explicit vector: no cancellation).
    """

    def __init__(self, fold: "_Fold", targets: np.ndarray, own: np.ndarray) -> None:
        self.y, self.z = targets[:, :, fold.rows], own[:, :, fold.rows]  # (B, E, m)
        self.yq, self.zq = self.y @ fold.q, self.z @ fold.q  # (B, E, k)
        z_out = self.z - self.zq @ fold.q_t
        y_out = self.y - self.yq @ fold.q_t
        self.zz_out = np.sum(z_out * z_out, axis=2)
        self.zy_out = np.sum(z_out * y_out, axis=2)
        self.zz = np.sum(self.z * self.z, axis=2)


class _Fold:
    """One fold's rows, the thin QR factors of its shared columns and the weights of its held-out mean."""

    def __init__(self, shared: np.ndarray, rows: np.ndarray, component: np.ndarray, alpha: np.ndarray) -> None:
        self.rows = rows
        psi = shared[:, rows]  # (B, m, K)
        self.q, self.r = np.linalg.qr(psi)  # (B, m, k), (B, k, K)
        self.q_t = self.q.transpose(0, 2, 1)
        self.squared_norms = np.einsum("bmk,bmk->bk", psi, psi)
        self.shared_t = psi.transpose(0, 2, 1)  # (B, K, m)
        # sum_j alpha_j mean_{i in j} r_i over the fold's rows as one dot product
        held_component = component[rows]
        counts = np.bincount(held_component, minlength=alpha.shape[0])
        self.row_weights = alpha[held_component] / counts[held_component]

    def parts(self, targets: np.ndarray, own: np.ndarray) -> _FoldParts:
        return _FoldParts(self, targets, own)


class _Split:
    """The pseudo-inverse of the shared columns on the fitting folds of one split, and its held-out fold."""

    def __init__(self, folds: list[_Fold], fitting: list[int], held: int) -> None:
        self.fitting, self.held = fitting, held
        norms = np.sqrt(np.sum([folds[f].squared_norms for f in fitting], axis=0))  # (B, K) on the fitting rows
        self.scale = np.where(norms > 0, 1.0 / np.where(norms > 0, norms, 1.0), 0.0)
        stacked = np.concatenate([folds[f].r for f in fitting], axis=1) * self.scale[:, None, :]
        u, singular, self.vt = np.linalg.svd(stacked, full_matrices=False)
        largest = singular.max(axis=1, initial=0.0)
        kept = singular > _RELATIVE_RANK_TOLERANCE * largest[:, None]
        u = u * kept[:, None, :]
        # each fitting fold's rows of U: the basis on its rows is Q_f U_f
        bounds = np.cumsum([0] + [folds[f].r.shape[1] for f in fitting])
        self.u = [u[:, bounds[k] : bounds[k + 1]] for k in range(len(fitting))]  # (B, k_f, K)
        self.inverse = np.divide(1.0, singular, out=np.zeros_like(singular), where=kept)
        # an own column's direction outside the shared columns, in unit-norm scaling, against the solver's cutoff
        self.cutoff = _RELATIVE_RANK_TOLERANCE * np.maximum(largest, 1.0)
        self.held_shared_t = folds[held].shared_t

    def residuals(self, parts: list[_FoldParts]) -> np.ndarray:
        """:return: ``(B, E, h)`` held-out residuals of the problems of ``parts``, fitted on the fitting folds"""
        fitting = [parts[f] for f in self.fitting]
        z_u = np.sum([p.zq @ u for p, u in zip(fitting, self.u, strict=True)], axis=0)  # (B, E, K) basis coordinates
        y_u = np.sum([p.yq @ u for p, u in zip(fitting, self.u, strict=True)], axis=0)
        zz = np.zeros(z_u.shape[:2])
        zy = np.zeros(z_u.shape[:2])
        sum_zz = np.zeros(z_u.shape[:2])
        for p, u in zip(fitting, self.u, strict=True):
            u_t = u.transpose(0, 2, 1)
            z_in = p.zq - z_u @ u_t  # the part inside span(Q_f) but outside the basis
            y_in = p.yq - y_u @ u_t
            zz += p.zz_out + np.sum(z_in * z_in, axis=2)
            zy += p.zy_out + np.sum(z_in * y_in, axis=2)
            sum_zz += p.zz
        independent = zz > self.cutoff[:, None] ** 2 * sum_zz
        own_coef = np.where(independent, zy / np.where(independent, zz, 1.0), 0.0)
        # the shared columns' coefficients pinv(psi) (y - own_coef z), back in the unscaled columns: (B, E, K)
        shared_coef = (((y_u - own_coef[:, :, None] * z_u) * self.inverse[:, None, :]) @ self.vt) * self.scale[:, None, :]
        held = parts[self.held]
        return held.y - own_coef[:, :, None] * held.z - shared_coef @ self.held_shared_t


def fit_shared_design_residual_means(
    targets: np.ndarray,
    shared: np.ndarray,
    own: np.ndarray,
    component: np.ndarray,
    alpha: np.ndarray,
    fit: CVFit = "crossfit",
    n_folds: int = 5,
) -> np.ndarray:
    """
    :func:`fit_residual_means` of problems whose designs share all columns but one: problem ``(b, e)`` regresses
    ``targets[b, e]`` on ``[shared[b], own[b, e]]``. The shared columns are projected out once per ``b`` and fold
    (:class:`ControlVariateProjection`), so the factorisations do not grow with the number ``E`` of problems that
    share them; the coefficients are the same minimum-norm solutions. With fewer than
    :data:`SHARED_DESIGN_MIN_PROBLEMS` problems per block the general solver (:func:`fit_residual_means`) runs
    instead (faster when the projection is used once).

    :param targets: ``(B, E, n)``
    :param shared: ``(B, n, K)`` the columns shared by the ``E`` problems of each ``b``
    :param own: ``(B, E, n)`` each problem's own column
    :param component: component index per trajectory ``(n,)``
    :param alpha: component proportions ``(M,)``
    :param fit: ``"crossfit"`` (unbiased) or ``"insample"``
    :param n_folds: requested folds for cross-fitting
    :return: ``(B, E)`` estimates
    """
    n = targets.shape[-1]
    if n == 0:
        raise ValueError("cannot estimate a gradient from zero trajectories")
    batches, problems = targets.shape[:2]
    if problems < SHARED_DESIGN_MIN_PROBLEMS:
        design = np.concatenate([np.broadcast_to(shared[:, None], (batches, problems, *shared.shape[1:])), own[..., None]], 3)
        general = fit_residual_means(
            targets.reshape(-1, n), design.reshape(batches * problems, n, -1), component, alpha, fit, n_folds
        )
        return general.reshape(batches, problems)
    return ControlVariateProjection(shared, component, alpha, fit, n_folds).residual_means(targets, own)


def control_variate_projection(
    cv_columns: np.ndarray,
    alpha_groups: np.ndarray,
    component: np.ndarray,
    alpha: np.ndarray,
    fit: CVFit = "crossfit",
    n_folds: int = 5,
) -> ControlVariateProjection:
    """
    The projection of the mixture control variates of every regressed time step, for :func:`cv_gradient`,
    :func:`pdcv_gradient` and the return estimates (``projection=``).

    :param cv_columns: mixture control variates ``(n, T', K)``: every step ``(n, T, K)`` for the per-decision
        estimators, the last one ``(n, 1, K)`` for CV
    :param alpha_groups: group proportions ``(K,)`` (to drop the collinear column)
    :param component: component index per trajectory ``(n,)``
    :param alpha: component proportions ``(M,)``
    :param fit: ``"crossfit"`` or ``"insample"``
    :param n_folds: folds for cross-fitting
    :return: one block per time step
    """
    psi = drop_dependent_column(np.asarray(cv_columns, dtype=np.float64), alpha_groups)
    return ControlVariateProjection(psi.transpose(1, 0, 2), component, alpha, fit, n_folds)


def cv_gradient(
    weights: np.ndarray,
    score_sums: np.ndarray,
    returns: np.ndarray,
    cv_columns: np.ndarray,
    alpha_groups: np.ndarray,
    component: np.ndarray,
    alpha: np.ndarray,
    fit: CVFit = "crossfit",
    n_folds: int = 5,
    projection: ControlVariateProjection | None = None,
) -> np.ndarray:
    """
    MIS estimator with regression control variates (eq. 8).

    Per coordinate d: ``y = w g_d R``, ``X = [psi_1 .. psi_K, w g_d]``.

    :param weights: balance-heuristic weights ``(n,)``
    :param score_sums: ``(n, d)``
    :param returns: ``(n,)``
    :param cv_columns: mixture control variates ``psi_g = q_g / q_alpha - 1`` ``(n, K)``
    :param alpha_groups: proportion of trajectories in each group ``(K,)`` (to drop the collinear column)
    :param component: component index per trajectory ``(n,)``
    :param alpha: component proportions ``(M,)``
    :param fit: ``"crossfit"`` or ``"insample"``
    :param n_folds: folds for cross-fitting
    :param projection: :func:`control_variate_projection` of ``cv_columns[:, None]`` with these settings, when
        computed already (it is shared with the return estimate on the same data)
    :return: gradient estimate ``(d,)``
    """
    weighted_scores = (weights[:, None] * score_sums).T  # (d, n)
    targets = weighted_scores * returns[None, :]
    if projection is not None:
        return projection.residual_means(targets[None], weighted_scores[None])[0]
    psi = drop_dependent_column(cv_columns, alpha_groups)
    return fit_shared_design_residual_means(targets[None], psi[None], weighted_scores[None], component, alpha, fit, n_folds)[0]


def pdcv_gradient(
    weights: np.ndarray,
    cumulative_scores: np.ndarray,
    discounted_rewards: np.ndarray,
    cv_columns: np.ndarray,
    alpha_groups: np.ndarray,
    component: np.ndarray,
    alpha: np.ndarray,
    fit: CVFit = "crossfit",
    n_folds: int = 5,
    projection: ControlVariateProjection | None = None,
) -> np.ndarray:
    """
    Per-decision MIS estimator with control variates: one regression per (t, d), summed over t.

    ``y_{i} = w_{i,t} G_{i,t,d} gamma^t r_{i,t}``, ``X = [psi_{1,t} .. psi_{K,t}, w_{i,t} G_{i,t,d}]`` with prefix
    control variates. Prefix quantities of a trajectory that ended before ``t`` stay frozen at its last step
    (they are functions of the stopped trajectory, which keeps every column's mean zero).

    :param weights: per-decision balance-heuristic weights ``(n, T)``
    :param cumulative_scores: ``(n, T, d)``
    :param discounted_rewards: ``(n, T)``
    :param cv_columns: prefix control variates ``(n, T, K)``
    :param alpha_groups: group proportions ``(K,)``
    :param component: component index per trajectory ``(n,)``
    :param alpha: component proportions ``(M,)``
    :param fit: ``"crossfit"`` or ``"insample"``
    :param n_folds: folds for cross-fitting
    :param projection: :func:`control_variate_projection` of ``cv_columns`` with these settings, when computed
        already (it is shared with the return estimate on the same data)
    :return: gradient estimate ``(d,)``
    """
    weighted_scores = weights[:, :, None] * cumulative_scores  # (n, T, d)
    targets = weighted_scores * discounted_rewards[:, :, None]
    if projection is not None:
        return projection.residual_means(targets.transpose(1, 2, 0), weighted_scores.transpose(1, 2, 0)).sum(axis=0)
    psi = drop_dependent_column(cv_columns, alpha_groups)  # (n, T, K')
    # Problems indexed by (t, d), sharing the control variates of step t: targets and own columns (T, d, n).
    per_problem = fit_shared_design_residual_means(
        targets.transpose(1, 2, 0), psi.transpose(1, 0, 2), weighted_scores.transpose(1, 2, 0), component, alpha, fit, n_folds
    )
    return per_problem.sum(axis=0)
