"""Refilling the elasticity stiffness into a fixed sparse pattern, for a new shear modulus.

The stiffness of the solid, K = int 2 G eps(u):eps(v) dx, is linear in the
shear-modulus values G at the quadrature points. Everything else (shape
function gradients, quadrature weights, where each element entry lands in the
CSR arrays) is fixed by the mesh, so it is computed once. A refill is then a
single loop over elements. :func:`refill_numpy` is the reference;
:func:`refill_numba` is the same arithmetic compiled, and a test holds them
equal.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np
import scipy.sparse as sp

__all__ = ["ElasticityPattern", "csr_positions", "refill_numba", "refill_numpy"]


def csr_positions(matrix: sp.csr_matrix, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """Index into ``matrix.data`` of each (row, col); -1 where the entry is not stored.

    ``matrix`` must have sorted indices.
    """
    n = np.int64(matrix.shape[1])
    counts = np.diff(matrix.indptr)
    keys = np.repeat(np.arange(matrix.shape[0], dtype=np.int64), counts) * n + matrix.indices
    want = rows.astype(np.int64) * n + cols.astype(np.int64)
    pos = np.searchsorted(keys, want)
    pos = np.minimum(pos, len(keys) - 1)
    return np.where(keys[pos] == want, pos, -1)


@dataclass
class ElasticityPattern:
    """Fixed data of the elasticity refill.

    Attributes
    ----------
    grads : ndarray, shape (E, Q, 10, 3)
        Gradients of the scalar P2 shape functions at the quadrature points.
    weights : ndarray, shape (E, Q)
        Quadrature weight times |det J|.
    slots : ndarray, shape (E, 30, 30), int32 (int64 for huge matrices)
        Position in the target CSR ``data`` of local entry (3 i + a, 3 j + b);
        -1 for entries that are dropped (constrained dofs).
    """

    grads: np.ndarray
    weights: np.ndarray
    slots: np.ndarray

    @classmethod
    def build(cls, scalar_basis, element_dofs: np.ndarray, target: sp.csr_matrix,
              dof_map: np.ndarray, offset: int = 0) -> ElasticityPattern:
        """Precompute the refill of a vector P2 stiffness into ``target``.

        Parameters
        ----------
        scalar_basis : skfem.CellBasis
            Scalar P2 basis (its gradients and ``dx`` are used).
        element_dofs : ndarray, shape (30, E)
            Global vector dofs of each element, local index 3 i + a.
        target : scipy.sparse.csr_matrix
            Matrix whose pattern holds every stiffness entry of the kept dofs.
        dof_map : ndarray
            Row/column of ``target`` for each global dof; -1 drops the dof.
        offset : int
            Added to mapped rows and columns (block offset in ``target``).
        """
        grads = np.stack([np.asarray(b[0].grad) for b in scalar_basis.basis])  # (10, 3, E, Q)
        grads = np.ascontiguousarray(grads.transpose(2, 3, 0, 1))
        weights = np.ascontiguousarray(scalar_basis.dx)
        mapped = dof_map[element_dofs]  # (30, E)
        rows = np.broadcast_to(mapped[:, None, :], (30, 30, mapped.shape[1]))
        cols = np.broadcast_to(mapped[None, :, :], (30, 30, mapped.shape[1]))
        keep = (rows >= 0) & (cols >= 0)
        index = np.int32 if target.nnz < 2**31 else np.int64
        found = csr_positions(target, rows[keep] + offset, cols[keep] + offset)
        if np.any(found < 0):
            raise ValueError("the target pattern lacks stiffness entries")
        slots = np.full(rows.shape, -1, dtype=index)
        slots[keep] = found
        del found, keep, rows, cols
        return cls(grads=grads, weights=weights, slots=np.ascontiguousarray(slots.transpose(2, 0, 1)))

    def restricted(self, elements: np.ndarray) -> tuple[ElasticityPattern, np.ndarray]:
        """The refill of ``elements`` alone, into the data at the positions they fill.

        Returns the pattern and those positions (sorted, into this pattern's ``data``): a
        refill of the returned pattern into ``data[positions]`` adds what a refill of this
        one adds with the shear modulus zero outside ``elements``, at a fraction of the cost.
        """
        slots = self.slots[elements]
        positions = np.unique(slots[slots >= 0])
        local = np.where(slots >= 0, np.searchsorted(positions, slots), -1).astype(slots.dtype)
        sub = ElasticityPattern(grads=np.ascontiguousarray(self.grads[elements]),
                                weights=np.ascontiguousarray(self.weights[elements]),
                                slots=np.ascontiguousarray(local))
        return sub, positions


def refill_numpy(pattern: ElasticityPattern, shear_modulus: np.ndarray, data: np.ndarray) -> None:
    """Add K(G) to ``data`` in place (NumPy reference).

    Parameters
    ----------
    pattern : ElasticityPattern
    shear_modulus : ndarray, shape (E, Q)
        G at the quadrature points, Pa.
    data : ndarray
        CSR data of the target matrix; stiffness entries are added to it.
    """
    w = shear_modulus * pattern.weights
    g = pattern.grads
    H = np.einsum("eq,eqic,eqjd->eijcd", w, g, g, optimize=True)  # (E, 10, 10, 3, 3)
    S = np.einsum("eijcc->eij", H)
    E = H.shape[0]
    local = np.einsum("eijba->eiajb", H).copy()
    for a in range(3):
        local[:, :, a, :, a] += S
    local = local.reshape(E, 30, 30)
    keep = pattern.slots >= 0
    data += np.bincount(pattern.slots[keep], weights=local[keep], minlength=data.size)


@numba.njit(cache=True, fastmath=False)
def _refill_kernel(grads, weights, slots, shear_modulus, data):  # pragma: no cover - compiled
    E, Q = weights.shape
    H = np.empty((10, 10, 3, 3))
    for e in range(E):
        H[:] = 0.0
        for q in range(Q):
            w = shear_modulus[e, q] * weights[e, q]
            for i in range(10):
                for c in range(3):
                    wgi = w * grads[e, q, i, c]
                    for j in range(10):
                        for d in range(3):
                            H[i, j, c, d] += wgi * grads[e, q, j, d]
        for i in range(10):
            for j in range(10):
                s = H[i, j, 0, 0] + H[i, j, 1, 1] + H[i, j, 2, 2]
                for a in range(3):
                    for b in range(3):
                        slot = slots[e, 3 * i + a, 3 * j + b]
                        if slot >= 0:
                            v = H[i, j, b, a]
                            if a == b:
                                v += s
                            data[slot] += v


def refill_numba(pattern: ElasticityPattern, shear_modulus: np.ndarray, data: np.ndarray) -> None:
    """Add K(G) to ``data`` in place (compiled; same arithmetic as :func:`refill_numpy`)."""
    _refill_kernel(pattern.grads, pattern.weights, pattern.slots,
                   np.ascontiguousarray(shear_modulus, dtype=np.float64), data)
