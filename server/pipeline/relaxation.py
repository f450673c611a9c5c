"""Probability relaxation with the cubic-surface terrain constraint (seed 000 eqs. 10, 11, 13-15).

Each feature i has n candidate disparities d_ij (3D, metres) with similarities R_ij. Initial probabilities
are p0_ij = R_ij / sum_j R_ij (eq. 11). Around every feature a cubic surface (eq. 10, written explicitly
over the grid plane: d(x, y) = sum_{i+j<=3} a_ij x^i y^j, one per component; on the surface z = h(x, y), so
the z terms of eq. 10 fold into these) is fitted to all candidate disparities of its neighbours N_p,
weighted by the neighbour weight w_k (eq. 15) times the candidate probability p_kl. The residual of a
candidate is the vector e_ij = d_ij - fitted_i. Compatibility C_ijkl = exp(-|e_ij - e_kl| / lambda) (eq. 13):
two candidates are compatible when they deviate from the fitted field in the same way; correct matches share
the (smooth) bias of an early, still contaminated fit, while wrong ones scatter, so this reading of the
residual as a vector separates them from the first round on;
support dp_ij = sum_k w_k sum_l C_ijkl p_kl / sum_k w_k; q_ij = c0 p_ij + c1 dp_ij; p_ij = q_ij / sum_j q_ij
(eq. 14). The surfaces are refitted every round; the loop stops when no probability changes by more than
``tolerance`` (1e-4 in the seed). Finally the most probable candidate is accepted when its residual is
within ``accept_residual_m`` (the seed's threshold d).

Because all candidates of a neighbour share its position, the weighted least-squares normal matrix of
feature i depends only on the w_k, and the fitted value at i is a fixed linear combination of the
neighbours' probability-weighted mean disparities: the prediction weights are computed once.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


@dataclass(frozen=True)
class RelaxationParams:
    """Relaxation settings; each value and why."""

    neighbours: int = 16  # a cubic has 10 coefficients: 16 neighbours leave 6 redundant observations
    max_neighbour_distance_m: float = math.inf  # neighbours beyond this are not support
    lambda_m: float = 0.03  # eq. 13 scale: mismatches sit >= 2 px (10 cm at 5 cm cells) off; exp(-10/3) ~ 0.04
    c0: float = 0.3  # eq. 14: memory of the previous round ...
    c1: float = 0.7  # ... and weight of neighbour support, so the terrain constraint decides ambiguities
    tolerance: float = 1e-4  # the seed's stop criterion on the probability change
    max_iterations: int = 300  # ambiguous features approach the 1e-4 criterion slowly; the flag reports it
    accept_residual_m: float = 0.09  # the seed's d: 3 lambda; a candidate farther off the fitted field is wrong
    # ... and d tightens to this many sigmas of the residuals themselves, sigma = median |e| / 1.538 (|e| of a
    # 3D Gaussian: median 1.538 sigma, 99 % quantile 3.37 sigma), never below lambda; 0 = d alone. It takes the
    # three components as equally noisy: were one to dominate, it would drop more good matches (up to 14 %)
    accept_residual_sigmas: float = 3.37
    ridge: float = 1e-3  # damps the higher-order terms where neighbours are few or nearly collinear


@dataclass(frozen=True)
class RelaxationResult:
    """Final probabilities, residuals, fitted disparities and the chosen candidate per feature (-1: none)."""

    probability: FloatArray
    residual_m: FloatArray
    fitted_m: FloatArray
    best: NDArray[np.int64]
    accepted: BoolArray
    iterations: int
    converged: bool


def _basis(x: FloatArray, y: FloatArray, degree: int) -> FloatArray:
    """Monomials x^i y^j, i + j <= degree, constant first."""
    terms = [x ** (s - j) * y ** j for s in range(degree + 1) for j in range(s + 1)]
    return np.stack(terms, axis=-1)


def _prediction_weights(xy: FloatArray, nbr: NDArray[np.int64], w: FloatArray, ridge: float) -> FloatArray:
    """G (F, K): fitted value at feature i = sum_k G_ik * (mean disparity of neighbour k)."""
    f, k = nbr.shape
    g = np.zeros((f, k))
    valid = w > 0
    count = valid.sum(axis=1)
    for degree, needed in ((3, 14), (2, 8), (1, 4), (0, 1)):
        sel = np.nonzero((count >= needed) & (g.sum(axis=1) == 0))[0]
        if sel.size == 0:
            continue
        rel = xy[nbr[sel]] - xy[sel, None, :]
        scale = np.maximum(np.max(np.abs(rel) * valid[sel, :, None], axis=(1, 2)), 1e-9)
        b = _basis(rel[..., 0] / scale[:, None], rel[..., 1] / scale[:, None], degree)  # (S, K, nb)
        ws = w[sel]
        a = np.einsum("sk,ska,skb->sab", ws, b, b)
        nb = b.shape[-1]
        reg = ridge * np.eye(nb)
        reg[0, 0] = 0.0
        a = a + reg[None] * np.maximum(ws.sum(axis=1), 1e-12)[:, None, None]
        e0 = np.zeros((sel.size, nb))
        e0[:, 0] = 1.0
        try:
            row = np.linalg.solve(a, e0[..., None])[..., 0]  # A^-1 e0 (A symmetric)
        except np.linalg.LinAlgError:
            row = np.einsum("sab,sb->sa", np.linalg.pinv(a), e0)
        g[sel] = np.einsum("sa,ska->sk", row, b) * ws
    return g


def update_probabilities(prob: FloatArray, support: FloatArray, valid: BoolArray,
                         p: RelaxationParams) -> tuple[FloatArray, float]:
    """One round of eq. 14: c0 p + c1 support over the valid candidates, renormalised; and the largest change."""
    q = np.where(valid, p.c0 * prob + p.c1 * support, 0.0)
    qs = q.sum(axis=1, keepdims=True)
    new = np.where(qs > 0, q / np.where(qs > 0, qs, 1.0), prob)
    return new, float(np.max(np.abs(new - prob)))


def relax(positions_m: FloatArray, disparity_m: FloatArray, similarity: FloatArray, valid: BoolArray,
          params: RelaxationParams | None = None) -> RelaxationResult:
    """Run the relaxation for F features with n candidates: positions (F, 2|3), disparity (F, n, 3)."""
    p = params or RelaxationParams()
    f, n = similarity.shape
    if f == 0:
        empty = np.zeros((0, n))
        return RelaxationResult(empty, empty, np.zeros((0, 3)), np.zeros(0, dtype=np.int64),
                                np.zeros(0, dtype=bool), 0, True)
    xy = positions_m[:, :2]
    k = min(p.neighbours, f - 1)
    r_valid = np.where(valid, np.maximum(similarity, 0.0), 0.0)
    total = r_valid.sum(axis=1, keepdims=True)
    has = total[:, 0] > 0
    prob = np.where(total > 0, r_valid / np.where(total > 0, total, 1.0), 0.0)  # eq. 11
    if k >= 1:
        dist, nbr = cKDTree(xy).query(xy, k=k + 1)
        dist, nbr = dist[:, 1:].reshape(f, k), nbr[:, 1:].reshape(f, k)
        nbr = np.where(np.isfinite(dist), nbr, 0)
        far = np.where(np.isfinite(dist), dist, 0.0).max(axis=1)
        scale = np.maximum(0.5 * far, 1e-9)[:, None, None]
        rel3 = positions_m[nbr] - positions_m[:, None, :]
        r2 = np.sum((rel3 / scale) ** 2, axis=-1)
        # eq. 15 with coordinates in units of half the neighbourhood radius: weights fall from 1 to e^-2
        w = np.exp(-r2 / 2.0) / math.sqrt(2 * math.pi)
        w = np.where(np.isfinite(dist) & (dist <= p.max_neighbour_distance_m) & has[nbr], w, 0.0)
    else:
        nbr = np.zeros((f, 0), dtype=np.int64)
        w = np.zeros((f, 0))
    g = _prediction_weights(xy, nbr, w, p.ridge)
    w_sum = np.maximum(w.sum(axis=1), 1e-300)
    disp = np.where(valid[..., None], disparity_m, 0.0)
    converged = False
    iterations = 0
    # candidate pairs (i's l-th, its k-th neighbour's m-th) where both are valid: the same every iteration, and
    # few (full-res twin: a fifth of the candidates valid, so 4 % of the pairs): the support is summed over
    # them alone instead of over the dense (F, n, K, n) block, which left the fixed 300 rounds at 15 ms each
    fi, li, ki, mi = np.nonzero(valid[:, :, None, None] & valid[nbr][:, None, :, :])
    nj = nbr[fi, ki]
    pair_w = w[fi, ki]
    target = fi * n + li
    no_support = g.sum(axis=1) == 0
    fitted = np.zeros((f, 3))
    resid_vec = np.zeros((f, n, 3))
    for iterations in range(1, p.max_iterations + 1):  # noqa: B007 - count is reported
        mean_d = np.einsum("fn,fnc->fc", prob, disp)
        fitted = np.einsum("fk,fkc->fc", g, mean_d[nbr]) if k >= 1 else mean_d
        fitted[no_support] = mean_d[no_support]
        resid_vec = disp - fitted[:, None, :]
        if k < 1:
            break
        d_ik = resid_vec[fi, li] - resid_vec[nj, mi]
        c = np.exp(-np.sqrt(np.einsum("pc,pc->p", d_ik, d_ik)) / p.lambda_m)  # eq. 13: exp(-|e_i - e_k| / lambda)
        # eq. 14, dp: sum_k w_k sum_l C p_kl over the valid pairs (an invalid one carries no support)
        support = np.bincount(target, weights=pair_w * c * prob[nj, mi], minlength=f * n).reshape(f, n)
        prob, change = update_probabilities(prob, support / w_sum[:, None], valid, p)
        if change <= p.tolerance:
            converged = True
            break
    # the residuals of the last round's fit (the probabilities' last update does not move it)
    resid = np.where(valid, np.linalg.norm(resid_vec, axis=-1), np.inf)
    best = np.argmax(np.where(valid, prob, -1.0), axis=1).astype(np.int64)
    best_res = resid[np.arange(f), best]
    limit = p.accept_residual_m
    if p.accept_residual_sigmas > 0 and has.any():
        limit = min(limit, max(p.lambda_m, p.accept_residual_sigmas * float(np.median(best_res[has])) / 1.538))
    accepted = has & (best_res <= limit)
    best = np.where(has, best, -1)
    return RelaxationResult(probability=prob, residual_m=np.where(np.isfinite(resid), resid, np.nan),
                            fitted_m=fitted, best=best, accepted=accepted, iterations=iterations,
                            converged=converged)
