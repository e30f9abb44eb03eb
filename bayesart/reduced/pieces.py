"""The offline greedy's growing pieces: columns, projected terms, the Gram's order, memory.

The residual-based error bound keeps, for every basis vector v_k, the pieces K_q v_k and
P_i v_k of the residual and their Gram matrix in the inverse of the energy inner
product: their number grows as (Q + n_corrections) r, Q the affine terms.
"""

from __future__ import annotations

import os

import numpy as np

__all__ = ["Columns", "Pieces", "Projections", "assemble", "check_memory"]


def check_memory(nf: int, Q: int, nb: int, max_size: int, eim_terms: int,
                 term_bytes: float = 0.0, wall_rows: int | None = None) -> None:
    """Refuse a greedy whose residual pieces would not fit in memory at ``max_size``.

    The error bound keeps every piece f, K_q v_k, P_i v_k and their Gram matrix: at basis
    size r, 1 + (1 + nb) r pieces of nf values (f, K_0 v_k, P_i v_k), (Q - 1) r pieces of
    ``wall_rows`` values (the spot's terms, zero off the wall; nf when not given) and
    (1 + (Q + nb) r)^2 values of the Gram, three times over for its growth;
    ``term_bytes`` are the affine terms' own (data and blocks).
    """
    n = 1 + (Q + nb) * max_size
    dense = 1 + (1 + nb) * max_size
    nw = nf if wall_rows is None else wall_rows
    need = 8.0 * (dense * nf + (n - dense) * nw + 3.0 * n * n) + term_bytes
    have = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    if need > 0.5 * have:
        raise ValueError(
            f"the reduced operator's error bound would need {need / 2**30:.0f} GiB at "
            f"`max_size` = {max_size} (of {have / 2**30:.0f} GiB here): its {Q} affine terms "
            f"({eim_terms} of the spot's EIM) each keep a piece per basis vector. Narrow the "
            "box of the spot's free parameters (alpha, z0, phi0), fix alpha, or lower "
            "`max_size`")


class Columns:
    """A matrix that grows by columns, stored with spare capacity (appends copy rarely)."""

    def __init__(self, n_rows: int, capacity: int = 64):
        self._data = np.zeros((n_rows, capacity))
        self.size = 0

    def append(self, cols: np.ndarray) -> None:
        """Append the columns of ``cols``."""
        need = self.size + cols.shape[1]
        if need > self._data.shape[1]:
            grown = np.zeros((self._data.shape[0], max(2 * self._data.shape[1], need)))
            grown[:, :self.size] = self._data[:, :self.size]
            self._data = grown
        self._data[:, self.size:need] = cols
        self.size = need

    @property
    def array(self) -> np.ndarray:
        """The columns so far (a view)."""
        return self._data[:, :self.size]


class Pieces:
    """The residual's pieces as growing columns, the wall's rows kept apart.

    The spot's affine terms are zero off the wall's rows (37 % of the free dofs on the
    default mesh), so their pieces K_q v_k keep only those rows; the others (f, K_0 v_k,
    P_i v_k: "dense") keep all. :meth:`cross` is the pieces' products with vectors,
    :meth:`columns` gives pieces back whole.
    """

    def __init__(self, n_rows: int, wall_rows: np.ndarray):
        self.n_rows = n_rows
        self.wall = np.asarray(wall_rows, dtype=np.int64)
        self.rest = np.setdiff1d(np.arange(n_rows), self.wall)
        self._wall = Columns(len(self.wall))
        self._rest = Columns(len(self.rest))
        self._dense: list[bool] = []

    @property
    def size(self) -> int:
        """Number of pieces."""
        return len(self._dense)

    def append(self, cols: np.ndarray, dense: bool) -> None:
        """Append the columns of ``cols`` (n_rows, m); not ``dense``: zero off the wall."""
        if not dense and np.any(cols[self.rest]):
            raise ValueError("a piece appended as the wall's only is not zero off the wall")
        self._wall.append(cols[self.wall])
        if dense:
            self._rest.append(cols[self.rest])
        self._dense.extend([dense] * cols.shape[1])

    def columns(self, start: int) -> np.ndarray:
        """The pieces from ``start`` on, whole: shape (n_rows, size - start)."""
        out = np.zeros((self.n_rows, self.size - start))
        out[self.wall] = self._wall.array[:, start:]
        dense = np.flatnonzero(self._dense)
        j = np.searchsorted(dense, start)  # the dense pieces from ``start`` on
        out[np.ix_(self.rest, dense[j:] - start)] = self._rest.array[:, j:]
        return out

    def cross(self, z: np.ndarray) -> np.ndarray:
        """g_n . z_m for every piece g_n and column z_m of ``z`` (n_rows, m): (size, m)."""
        out = self._wall.array.T @ z[self.wall]
        out[np.flatnonzero(self._dense)] += self._rest.array.T @ z[self.rest]
        return out


class Projections:
    """V^T K_q V and V^T P_i V, grown by one basis vector at a time (no re-projection).

    Keeps the correction loads P_i v_k of the basis vectors (``loads``), which the greedy
    also needs for the next snapshot's corrections.
    """

    def __init__(self, n_rows: int, n_terms: int, n_corrections: int):
        self.A = np.zeros((n_terms, 0, 0))
        self.P = np.zeros((n_corrections, 0, 0))
        self.loads = [Columns(n_rows) for _ in range(n_corrections)]

    def add(self, V: np.ndarray, KVk: np.ndarray, Pk: np.ndarray) -> None:
        """Basis V (the new vector last), K_q v_new and P_i v_new as columns."""
        r = V.shape[1]
        A = np.zeros((self.A.shape[0], r, r))
        A[:, :r - 1, :r - 1] = self.A
        col = V.T @ KVk  # (r, Q): v_j . K_q v_new, and by symmetry v_new . K_q v_j
        A[:, :, r - 1] = col.T
        A[:, r - 1, :] = col.T
        P = np.zeros((self.P.shape[0], r, r))
        P[:, :r - 1, :r - 1] = self.P
        v = V[:, -1]
        for i, Pi in enumerate(self.loads):
            P[i, r - 1, :r - 1] = v @ Pi.array  # v_new . P_i v_j for the old j
            Pi.append(Pk[:, i:i + 1])
        P[:, :, r - 1] = (V.T @ Pk).T
        self.A, self.P = A, P


def assemble(st, V, proj, labels, gram, nb, Q) -> dict:
    """Projected state matrices, and the Gram matrix ordered [f | K_0 V | ... | P_0 V | ...]."""
    A_q = 0.5 * (proj.A + proj.A.transpose(0, 2, 1))  # symmetric to round-off; make it exact
    out = {"A_base": A_q[0], "A_terms": A_q[1:], "f": V.T @ st.f1, "P": proj.P.copy()}
    r = V.shape[1]
    index = {lab: n for n, lab in enumerate(labels)}
    order = [0]
    for q in range(Q):
        order += [index[("K", q, k)] for k in range(r)]
    for i in range(nb):
        order += [index[("P", i, k)] for k in range(r)]
    order = np.array(order)
    out["gram"] = gram[np.ix_(order, order)]
    return out
