"""Relaxation support summed over the valid candidate pairs only: the same probabilities, choices and acceptances
as the dense (F, n, K, n) sum of eq. 14 it replaced, on features where most candidates are missing."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from server.pipeline.relaxation import (
    RelaxationParams,
    RelaxationResult,
    _prediction_weights,
    relax,
    update_probabilities,
)

F64 = NDArray[np.float64]


def dense_relax(positions_m: F64, disparity_m: F64, similarity: F64, valid: NDArray[np.bool_],
                p: RelaxationParams) -> RelaxationResult:
    """The dense form of relax (eq. 14 over every candidate pair, invalid ones zeroed), as it was before."""
    f, n = similarity.shape
    xy = positions_m[:, :2]
    k = min(p.neighbours, f - 1)
    r_valid = np.where(valid, np.maximum(similarity, 0.0), 0.0)
    total = r_valid.sum(axis=1, keepdims=True)
    has = total[:, 0] > 0
    prob = np.where(total > 0, r_valid / np.where(total > 0, total, 1.0), 0.0)
    dist, nbr = cKDTree(xy).query(xy, k=k + 1)
    dist, nbr = dist[:, 1:].reshape(f, k), nbr[:, 1:].reshape(f, k)
    far = dist.max(axis=1)
    rel3 = positions_m[nbr] - positions_m[:, None, :]
    r2 = np.sum((rel3 / np.maximum(0.5 * far, 1e-9)[:, None, None]) ** 2, axis=-1)
    w = np.where(has[nbr], np.exp(-r2 / 2.0) / math.sqrt(2 * math.pi), 0.0)
    g = _prediction_weights(xy, nbr, w, p.ridge)
    w_sum = np.maximum(w.sum(axis=1), 1e-300)
    disp = np.where(valid[..., None], disparity_m, 0.0)
    pair_valid = valid[:, :, None, None] & valid[nbr][:, None, :, :]
    converged, iterations = False, 0
    resid = np.zeros((f, n))
    for iterations in range(1, p.max_iterations + 1):  # noqa: B007
        mean_d = np.einsum("fn,fnc->fc", prob, disp)
        fitted = np.einsum("fk,fkc->fc", g, mean_d[nbr])
        no_support = g.sum(axis=1) == 0
        fitted[no_support] = mean_d[no_support]
        resid_vec = disp - fitted[:, None, :]
        resid = np.where(valid, np.linalg.norm(resid_vec, axis=-1), np.inf)
        d_ik = resid_vec[:, :, None, None, :] - resid_vec[nbr][:, None, :, :, :]
        c = np.where(pair_valid, np.exp(-np.sqrt(np.einsum("...c,...c->...", d_ik, d_ik)) / p.lambda_m), 0.0)
        support = np.einsum("fk,fikl,fkl->fi", w, c, prob[nbr]) / w_sum[:, None]
        prob, change = update_probabilities(prob, support, valid, p)
        if change <= p.tolerance:
            converged = True
            break
    best = np.argmax(np.where(valid, prob, -1.0), axis=1).astype(np.int64)
    best_res = resid[np.arange(f), best]
    limit = min(p.accept_residual_m, max(p.lambda_m, p.accept_residual_sigmas * float(np.median(best_res[has]))
                                         / 1.538))
    accepted = has & (best_res <= limit)
    return RelaxationResult(prob, np.where(np.isfinite(resid), resid, np.nan), fitted, np.where(has, best, -1),
                            accepted, iterations, converged)


def candidates(seed: int, f: int = 300, n: int = 5, valid_share: float = 0.25) -> tuple[F64, F64, F64,
                                                                                          NDArray[np.bool_]]:
    """Features on a 6 m square moved by a smooth field; one candidate near the truth, the others wrong."""
    rng = np.random.default_rng(seed)
    xy = rng.uniform(0.0, 6.0, (f, 2))
    pos = np.column_stack([xy, 0.1 * np.sin(xy[:, 0])])
    truth = np.column_stack([0.2 * np.cos(xy[:, 1] / 3), 0.1 + 0.05 * xy[:, 0] / 6, -0.05 * np.ones(f)])
    disp = truth[:, None, :] + rng.normal(0.0, 0.25, (f, n, 3))
    right = rng.integers(0, n, f)
    disp[np.arange(f), right] = truth + rng.normal(0.0, 0.005, (f, 3))
    sim = rng.uniform(0.3, 1.0, (f, n))
    valid = rng.uniform(size=(f, n)) < valid_share
    valid[np.arange(f), right] |= rng.uniform(size=f) < 0.8  # most features keep their right candidate
    valid[:7] = False  # and a few have none at all
    return pos, disp, sim, valid


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_pair_sum_gives_the_dense_result(seed: int) -> None:
    pos, disp, sim, valid = candidates(seed)
    params = replace(RelaxationParams(), max_iterations=120)
    got = relax(pos, disp, sim, valid, params)
    want = dense_relax(pos, disp, sim, valid, params)
    assert got.iterations == want.iterations
    np.testing.assert_allclose(got.probability, want.probability, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(got.best, want.best)
    np.testing.assert_array_equal(got.accepted, want.accepted)
    np.testing.assert_allclose(got.residual_m, want.residual_m, rtol=0, atol=1e-12)
    assert 0.3 * len(pos) < got.accepted.sum()  # the fixture exercises acceptance, not only rejection
