r"""Optimal choice of n measurements out of N candidates, by their Fisher information.

Each candidate i (a point with all its components and times, say) adds a positive
semi-definite block B_i (k x k) to the Fisher information, so a design S of n
candidates has

    F(S) = F_0 + sum_{i in S} B_i,

F_0 the information of what is measured anyway (and of the prior, when it has
one). The criteria, each to be maximized and concave in F:

- ``"D"``: log det F (the Laplace approximation's expected information gain,
  up to a constant, and invariant to the parameters' units);
- ``"A"``: -sum_j Var_j / s_j^2, the Cramér-Rao variances relative to each parameter's
  scale s_j (the callers pass :func:`~bayesart.estimation.crlb.parameter_scales`: the
  value of a modulus or alpha, one length unit or radian for the spot's centre);
- ``"c"``: -Var_j / s_j^2 of one parameter ``target``.

Locally the blocks are those at one theta; Bayesian designs average the
criterion over prior draws theta_1..theta_m (blocks of shape (m, N, k, k)).

:func:`optimal_design` picks greedily (each step the candidate that raises the
criterion most, evaluated for all candidates at once), then exchanges (Fedorov):
a chosen candidate is swapped for an unchosen one while that raises the
criterion. Its value is a lower bound of the optimum over n-subsets. An upper
bound comes from the continuous relaxation (weights 0 <= w_i <= 1 summing to n,
where the criterion is concave): at any feasible w, phi(w) + max_s <grad phi(w),
s - w> bounds the relaxation's optimum, hence the integer one, from above
(the Frank-Wolfe duality gap); a few Frank-Wolfe steps from the design tighten it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["CRITERIA", "Design", "criterion_value", "optimal_design"]

CRITERIA = ("D", "A", "c")


@dataclass(frozen=True)
class Design:
    """Result of :func:`optimal_design`.

    Attributes
    ----------
    chosen : ndarray of int, shape (n,)
        Indices of the chosen candidates, sorted.
    criterion : str
    value : float
        The criterion at ``chosen`` (averaged over the draws): a lower bound of the
        optimum over n-subsets.
    upper_bound : float
        An upper bound of that optimum (the relaxation's duality gap).
    greedy_path : ndarray, shape (n,)
        The criterion after each greedy step (before the exchanges).
    order : ndarray of int, shape (n,)
        The candidates in the order the greedy picked them (before the exchanges): its
        first j are the greedy design of j.
    exchanges : int
        Swaps the exchange passes made.
    information : ndarray, shape (m, k, k)
        F at the design, per draw.
    """

    chosen: np.ndarray
    criterion: str
    value: float
    upper_bound: float
    greedy_path: np.ndarray
    exchanges: int
    information: np.ndarray
    order: np.ndarray

    @property
    def gap(self) -> float:
        """Upper bound minus value: how far from optimal the design can be."""
        return self.upper_bound - self.value


def _as_blocks(blocks) -> np.ndarray:
    B = np.asarray(blocks, dtype=float)
    if B.ndim == 3:
        B = B[None]
    if B.ndim != 4 or B.shape[2] != B.shape[3]:
        raise ValueError("`blocks` must have shape (N, k, k) or (m, N, k, k) (per draw), but "
                         f"got {np.shape(blocks)}")
    if not np.all(np.isfinite(B)):
        raise ValueError("`blocks` must be finite")
    return B


def _weights(criterion: str, scale: np.ndarray, target: int | None) -> np.ndarray:
    """The matrix W of -tr(W F^-1) for A and c (relative variances)."""
    k = len(scale)
    if criterion == "A":
        return np.diag(1.0 / scale**2)
    w = np.zeros((k, k))
    w[target, target] = 1.0 / scale[target] ** 2
    return w


def criterion_value(F: np.ndarray, criterion: str = "D", scale=None, target: int | None = None
                    ) -> np.ndarray:
    """The criterion of information matrices ``F`` (..., k, k); -inf where F is singular."""
    F = np.asarray(F, dtype=float)
    if criterion == "D":
        sign, logdet = np.linalg.slogdet(F)
        return np.where(sign > 0, logdet, -np.inf)
    k = F.shape[-1]
    scale = np.ones(k) if scale is None else np.asarray(scale, dtype=float)
    W = _weights(criterion, scale, target)
    # singular or not is judged on F scaled to unit diagonal: the parameters' units (Pa
    # against mm^-2) put the raw eigenvalues 1e12 apart when F is perfectly regular
    d = np.sqrt(np.clip(np.einsum("...ii->...i", F), 0, None))
    dd = d[..., :, None] * d[..., None, :]
    good = np.all(d > 0, axis=-1)
    S = np.where(good[..., None, None], F / np.where(dd > 0, dd, 1.0), np.eye(k))
    eig = np.linalg.eigvalsh(0.5 * (S + np.swapaxes(S, -1, -2)))
    ok = good & (eig[..., 0] > 1e-12 * eig[..., -1])
    S = np.where(ok[..., None, None], S, np.eye(k))
    inv = np.linalg.inv(S) / np.where(dd > 0, dd, 1.0)  # F^-1 = D^-1 S^-1 D^-1
    val = -np.einsum("ij,...ji->...", W, inv)
    return np.where(ok, val, -np.inf)


def _gradient(F: np.ndarray, criterion: str, W: np.ndarray | None) -> np.ndarray:
    """The derivative of phi in F (symmetric), per draw: F^-1 (D) or F^-1 W F^-1 (A, c)."""
    Finv = np.linalg.inv(F)
    if criterion == "D":
        return Finv
    return Finv @ W @ Finv


def optimal_design(blocks, n: int, criterion: str = "D", base=None, scale=None,
                   target: int | None = None, exchange: bool = True, max_passes: int = 20,
                   frank_wolfe: int = 50) -> Design:
    """Choose ``n`` of the candidates that maximize the criterion of their information.

    Parameters
    ----------
    blocks : array_like, shape (N, k, k) or (m, N, k, k)
        Each candidate's Fisher information (per prior draw for a Bayesian design).
    n : int
        Candidates to choose, 1 <= n <= N.
    criterion : {"D", "A", "c"}
    base : array_like, shape (k, k) or (m, k, k), optional
        F_0: the information of what is measured anyway (and of the prior). Zero by
        default; the greedy's first steps then compare candidates by a tiny ridge.
    scale : array_like, shape (k,), optional
        The parameters' values, which make A and c relative (ones by default).
    target : int, optional
        The parameter of the ``"c"`` criterion (its index).
    exchange : bool
        Run exchange passes after the greedy selection.
    max_passes : int
        Exchange passes at most.
    frank_wolfe : int
        Frank-Wolfe steps on the relaxation that tighten the upper bound.

    Returns
    -------
    Design
    """
    if criterion not in CRITERIA:
        raise ValueError(f"`criterion` must be one of {CRITERIA}, but got {criterion!r}")
    B = _as_blocks(blocks)
    m, N, k, _ = B.shape
    if not (isinstance(n, int | np.integer) and 1 <= n <= N):
        raise ValueError(f"`n` must be an integer in [1, {N}] (the candidates), but got {n!r}")
    if criterion == "c" and not (isinstance(target, int | np.integer) and 0 <= target < k):
        raise ValueError(f"the 'c' criterion needs `target`, a parameter index in [0, {k - 1}], "
                         f"but got {target!r}")
    scale = np.ones(k) if scale is None else np.abs(np.asarray(scale, dtype=float))
    if scale.shape != (k,) or not np.all(scale > 0):
        raise ValueError(f"`scale` must be {k} non-zero values (the parameters' sizes), but "
                         f"got {scale}")
    F0 = np.zeros((m, k, k)) if base is None else np.broadcast_to(
        np.asarray(base, dtype=float), (m, k, k)).copy()
    # a ridge far below any candidate's information, diagonal in the mean candidate's own
    # diagonal (so that it does not depend on the parameters' units): it ranks the first,
    # rank-deficient steps
    mean_diag = np.einsum("mnii->mi", B) / N  # (m, k)
    ridge = 1e-9 * np.einsum("mi,ij->mij", np.where(mean_diag > 0, mean_diag, 1.0), np.eye(k))
    W = None if criterion == "D" else _weights(criterion, scale, target)

    def phi(F):  # (..., m, k, k) -> (...,) averaged over the draws
        return criterion_value(F + ridge, criterion, scale, target).mean(axis=-1)

    chosen = np.zeros(N, dtype=bool)
    F = F0.copy()
    path = np.empty(n)
    order = np.empty(n, dtype=int)
    for step in range(n):
        vals = phi(F[None] + np.swapaxes(B, 0, 1))  # (N,)
        vals[chosen] = -np.inf
        best = int(np.argmax(vals))
        chosen[best] = True
        F += B[:, best]
        path[step], order[step] = vals[best], best
    swaps = 0
    if exchange and n < N:
        current = float(phi(F[None])[0])
        for _ in range(max_passes):
            improved = False
            for j in np.flatnonzero(chosen):
                Fj = F - B[:, j]
                vals = phi(Fj[None] + np.swapaxes(B, 0, 1))
                vals[chosen] = -np.inf
                i = int(np.argmax(vals))
                if vals[i] > current + 1e-12 * max(abs(current), 1.0):
                    chosen[j], chosen[i] = False, True
                    F, current, swaps, improved = Fj + B[:, i], float(vals[i]), swaps + 1, True
            if not improved:
                break
    value = float(criterion_value(F, criterion, scale, target).mean())  # without the ridge
    upper = _relaxation_bound(B, F0, ridge, chosen.astype(float), n, criterion, W, phi,
                              frank_wolfe)
    return Design(np.flatnonzero(chosen), criterion, value, max(upper, value), path, swaps,
                  F, order)


def _relaxation_bound(B, F0, ridge, w, n, criterion, W, phi, steps) -> float:
    """The least Frank-Wolfe duality bound phi(w) + <grad, s - w> over a few steps from w."""
    best = np.inf
    for t in range(steps + 1):
        F = F0 + np.einsum("n,mnij->mij", w, B)
        g = _gradient(F + ridge, criterion, W)  # (m, k, k)
        grad = np.einsum("mij,mnji->n", g, B) / B.shape[0]  # d phi / d w_i
        s = np.zeros_like(w)
        s[np.argsort(grad)[-n:]] = 1.0  # the capped simplex's best vertex
        value = float(phi(F[None])[0])
        best = min(best, value + float(grad @ (s - w)))
        if t == steps:
            break
        # line search on the segment w + gamma (s - w), by golden section
        lo, hi = 0.0, 1.0
        for _ in range(30):
            a, b = lo + 0.382 * (hi - lo), lo + 0.618 * (hi - lo)
            fa = phi((F0 + np.einsum("n,mnij->mij", w + a * (s - w), B))[None])[0]
            fb = phi((F0 + np.einsum("n,mnij->mij", w + b * (s - w), B))[None])[0]
            lo, hi = (lo, b) if fa >= fb else (a, hi)
        w = w + 0.5 * (lo + hi) * (s - w)
    return best
