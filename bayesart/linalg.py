"""Sparse direct solves: MKL PARDISO where it is installed, SuperLU otherwise."""

from __future__ import annotations

import ctypes
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

__all__ = ["Factorized", "KrylovResult", "condition_number", "equilibrate", "preconditioned_solve",
           "solve_sparse"]

try:  # pragma: no cover - depends on the platform
    import pypardiso as _pardiso
except ImportError:  # pragma: no cover
    _pardiso = None
# Factorized calls PARDISO's phases through pypardiso's (private) call: a pypardiso without
# it falls back to SuperLU rather than failing
if _pardiso is not None and getattr(_pardiso.PyPardisoSolver, "_call_pardiso",
                                    None) is None:  # pragma: no cover
    _pardiso = None
if _pardiso is not None:  # and sets PARDISO's defaults through MKL's own pardisoinit
    try:
        _pardiso.PyPardisoSolver().libmkl.pardisoinit  # noqa: B018
    except (AttributeError, OSError):  # pragma: no cover
        _pardiso = None


def solve_sparse(A: sp.spmatrix, b: np.ndarray) -> np.ndarray:
    """Solve ``A x = b`` for a sparse square ``A`` (one or several right-hand sides).

    Raises
    ------
    FloatingPointError
        When the solution is not finite (a singular system).
    """
    if _pardiso is not None:
        x = _pardiso.spsolve(sp.csr_matrix(A), np.asarray(b, dtype=float))
    else:  # pragma: no cover
        x = spla.splu(sp.csc_matrix(A), permc_spec="COLAMD").solve(np.asarray(b, dtype=float))
    if not np.all(np.isfinite(x)):
        raise FloatingPointError("the linear system is singular (non-finite solution)")
    return x


class Factorized:
    """A sparse matrix factorized once, for many solves (its own PARDISO instance).

    Parameters
    ----------
    A : sparse matrix
        Square and nonsingular.
    symmetric : bool
        ``A`` is symmetric (possibly indefinite, e.g. a saddle point): PARDISO then
        factorizes the upper triangle of the equilibrated ``D A D`` (:func:`equilibrate`)
        as real symmetric indefinite, about half the work of the general LU. Without the
        equilibration its pivoting fails on the solid's SI-scaled saddle point.
    refinement : int
        PARDISO's iterative refinement steps per solve (its ``iparm(8)``; PARDISO does
        two whenever it had to perturb a pivot). Each one is another back-solve and a
        product with ``A``: two of them (PARDISO's default) made a solve of the solid 2.4
        times as long (0.156 against 0.064 s for one right-hand side, 1.61 against 0.41 s
        for 25, default scene) and changed the solution by 8e-14 of its size, so none
        by default.

    Notes
    -----
    PARDISO's analysis (fill-reducing ordering, symbolic factorization) depends only
    on the sparsity pattern; :meth:`refactorize` keeps it, and the scaling D, for a
    matrix of the same pattern with new values, so that a new parameter costs only
    the numerical factorization (about half of the first one on the solid).
    """

    def __init__(self, A: sp.spmatrix, symmetric: bool = False, refinement: int = 0):
        if refinement < 0:
            raise ValueError(f"`refinement` must be a number of steps >= 0, but got {refinement}")
        self.shape = A.shape
        self._d = None
        self._scaled_pattern = None
        if _pardiso is not None:
            if symmetric:
                self._d = equilibrate(A, iterations=5)  # a rough scale is all pivoting needs
            self._solver = _pardiso.PyPardisoSolver(mtype=-2 if symmetric else 11)
            _pardiso_defaults(self._solver)
            self._solver.set_iparm(8, int(refinement))
            if symmetric:  # scaling and weighted matching, as PARDISO advises for saddle points:
                # without, the coarse solid's factorization perturbs a pivot, and PARDISO then
                # refines every solve (two more back-solves) whatever ``refinement`` says
                self._solver.set_iparm(11, 1)
                self._solver.set_iparm(13, 1)
            self._A = self._pardiso_matrix(A)
            self._fast = None  # the refill map, made on the first refactorize
            self._solver.set_statistical_info_off()
            self._phase(11)  # analysis: the ordering and the symbolic factorization
            self._phase(22)
            self._lu = None
        else:  # pragma: no cover
            self._solver = None
            self._lu = spla.splu(sp.csc_matrix(A), permc_spec="COLAMD")

    def _pardiso_matrix(self, A: sp.spmatrix) -> sp.csr_matrix:
        if self._d is None:
            A = sp.csr_matrix(A, dtype=float, copy=True)
            A.sort_indices()
            return A
        return _upper_with_diagonal(_scaled(A, self._d))

    def _refill_map(self, A: sp.spmatrix):
        """Where PARDISO's entries sit in a canonical CSR ``A`` of this pattern, and their scale.

        The matrix PARDISO holds is then a fixed selection of ``A.data`` times fixed
        factors (zero where it stores a diagonal entry that ``A`` does not). Found by
        passing entry numbers through the same reshaping. None unless ``A`` is canonical.
        """
        A = sp.csr_matrix(A)
        if not A.has_canonical_format:
            return None
        ids = sp.csr_matrix((np.arange(1, A.nnz + 1, dtype=float), A.indices, A.indptr),
                            shape=A.shape)
        M = _upper_with_diagonal(ids) if self._d is not None else ids
        if not (np.array_equal(M.indptr, self._A.indptr)
                and np.array_equal(M.indices, self._A.indices)):  # pragma: no cover
            return None
        pick = M.data.astype(np.int64) - 1
        factor = np.ones(M.nnz)
        if self._d is not None:
            rows = np.repeat(np.arange(M.shape[0]), np.diff(M.indptr))
            factor = self._d[rows] * self._d[M.indices]
        factor[pick < 0] = 0.0
        pick[pick < 0] = 0
        return A.indptr.copy(), A.indices.copy(), pick, factor

    def _phase(self, phase: int, b: np.ndarray | None = None) -> np.ndarray:
        # pypardiso's own solve re-analyses a matrix it did not factorize; the phases are
        # called directly to keep the analysis (11), refill the factors (22), solve (33)
        self._solver.set_phase(phase)
        rhs = np.zeros((self.shape[0], 1)) if b is None else np.asfortranarray(b)
        return self._solver._call_pardiso(self._A, rhs)

    def refactorize(self, A: sp.spmatrix) -> None:
        """Factorize ``A``, of the same sparsity pattern, in place of the matrix held.

        Raises
        ------
        ValueError
            When the pattern of ``A`` is not the one analysed.
        """
        if self._lu is not None:  # pragma: no cover - SuperLU has no separate analysis
            self._lu = spla.splu(sp.csc_matrix(A), permc_spec="COLAMD")
            return
        if self._solver is None:
            raise RuntimeError("the factorization was freed")
        A = A if sp.isspmatrix_csr(A) or isinstance(A, sp.csr_array) else sp.csr_matrix(A)
        if self._fast is None:
            self._fast = self._refill_map(A) or False  # False: A is not canonical
        fast = self._fast or None
        if (fast is not None and A.has_canonical_format and np.array_equal(A.indptr, fast[0])
                and np.array_equal(A.indices, fast[1])):
            # the same stored pattern: pick and scale the entries, no re-slicing
            M = sp.csr_matrix((A.data[fast[2]] * fast[3], self._A.indices, self._A.indptr),
                              shape=self.shape)
        else:
            M = self._pardiso_matrix(A)
            if not (np.array_equal(M.indptr, self._A.indptr)
                    and np.array_equal(M.indices, self._A.indices)):
                raise ValueError("`A` must have the sparsity pattern of the matrix first "
                                 "factorized")
        self._A = M
        self._phase(22)

    def free(self) -> None:
        """Release the factorization (MKL holds it until told to let go)."""
        if self._lu is None and self._solver is not None:
            self._solver.free_memory(everything=True)
            self._solver = None

    def __del__(self):
        try:
            self.free()
        except Exception:  # pragma: no cover - interpreter shutdown
            pass

    def scaled(self, A: sp.spmatrix) -> sp.csr_matrix:
        """``D A D`` with this factorization's scaling (:attr:`scale`), in A's stored pattern.

        The products d_i d_j of a pattern are kept, so that matrices of the pattern seen
        last (one per parameter, say) cost one multiplication of their entries.
        """
        A = A if sp.isspmatrix_csr(A) else sp.csr_matrix(A)
        kept = self._scaled_pattern
        if (kept is not None and A.has_canonical_format and np.array_equal(A.indptr, kept[0])
                and np.array_equal(A.indices, kept[1])):
            return sp.csr_matrix((A.data * kept[2], A.indices, A.indptr), shape=A.shape)
        S = _scaled(A, self.scale)
        if A.has_canonical_format:
            rows = np.repeat(np.arange(A.shape[0]), np.diff(A.indptr))
            self._scaled_pattern = (A.indptr.copy(), A.indices.copy(),
                                    self.scale[rows] * self.scale[A.indices])
        return S

    @property
    def scale(self) -> np.ndarray:
        """The diagonal of the symmetric scaling D it factorized ``D A D`` with (ones without)."""
        return np.ones(self.shape[0]) if self._d is None else self._d

    def solve(self, b: np.ndarray) -> np.ndarray:
        """Solve ``A x = b`` (one or several right-hand sides)."""
        if self._lu is None and self._solver is None:
            raise RuntimeError("the factorization was freed")
        b = np.asarray(b, dtype=float)
        if self._lu is None:
            B = b[:, None] if b.ndim == 1 else b
            if self._d is not None:  # x = D (D A D)^-1 D b
                x = self._d[:, None] * self._phase(33, self._d[:, None] * B)
            else:
                x = self._phase(33, B)
            x = x[:, 0] if b.ndim == 1 else x
        else:  # pragma: no cover
            x = self._lu.solve(b)
        if not np.all(np.isfinite(x)):
            raise FloatingPointError("the linear system is singular (non-finite solution)")
        return x


def _pardiso_defaults(solver) -> None:
    """Fill a new pypardiso solver's ``iparm`` with PARDISO's defaults for its matrix type.

    pypardiso leaves ``iparm`` zero, and PARDISO then overwrites every entry with its
    defaults at the first call, so that a value set before it (the refinement steps)
    would be lost; ``pardisoinit`` sets them first.
    """
    mtype = ctypes.c_int32(solver.mtype)
    solver.libmkl.pardisoinit(solver.pt.ctypes.data_as(ctypes.c_void_p), ctypes.byref(mtype),
                              solver.iparm.ctypes.data_as(ctypes.POINTER(ctypes.c_int32)))


def _scaled(A: sp.spmatrix, d: np.ndarray) -> sp.csr_matrix:
    """D A D for the diagonal D = diag(d), in the stored pattern of ``A`` (zeros kept).

    A sparse product would drop entries that happen to be zero for some values, and the
    pattern would then change with them.
    """
    A = sp.csr_matrix(A, dtype=float, copy=True)
    A.sum_duplicates()
    rows = np.repeat(np.arange(A.shape[0]), np.diff(A.indptr))
    A.data = A.data * d[rows] * d[A.indices]
    return A


def _upper_with_diagonal(A: sp.spmatrix) -> sp.csr_matrix:
    """Upper triangle of ``A`` in CSR with every diagonal entry stored.

    PARDISO's symmetric input: a zero diagonal entry, as in an incompressible pressure
    block, must still be present.
    """
    A = sp.csr_matrix(A)
    A.sum_duplicates()  # sorted indices, no duplicates
    n = A.shape[0]
    rows = np.repeat(np.arange(n), np.diff(A.indptr))
    upper = A.indices >= rows
    has_diagonal = np.zeros(n, dtype=bool)
    has_diagonal[rows[A.indices == rows]] = True
    if np.all(has_diagonal):  # the stored pattern holds the diagonal: slice it
        counts = np.bincount(rows[upper], minlength=n)
        indptr = np.concatenate([[0], np.cumsum(counts)])
        return sp.csr_matrix((A.data[upper], A.indices[upper], indptr), shape=A.shape)
    U = sp.triu(A, k=1, format="coo")
    diag = np.asarray(A.diagonal(), dtype=float)
    M = sp.csr_matrix((np.concatenate([diag, U.data]),
                       (np.concatenate([np.arange(n), U.row]),
                        np.concatenate([np.arange(n), U.col]))), shape=A.shape)
    M.sort_indices()
    return M


def equilibrate(A: sp.spmatrix, iterations: int = 20, tol: float = 1e-3) -> np.ndarray:
    """Symmetric scaling ``d`` that makes every row and column of ``D A D`` of max-norm ~1.

    Ruiz's iteration: d <- d / sqrt(max_j |(D A D)_ij|), which keeps a
    symmetric matrix symmetric. It brings blocks of very different size (the
    solid's G h next to its h^2 divergence block, SI lengths) to one scale.

    Returns
    -------
    ndarray
        The diagonal of D (rows that are entirely zero keep 1).
    """
    A = sp.csr_matrix(A, dtype=float)
    A.sum_duplicates()
    mag = np.abs(A.data)
    rows = np.repeat(np.arange(A.shape[0]), np.diff(A.indptr))
    nonempty = np.diff(A.indptr) > 0
    starts = A.indptr[:-1][nonempty]
    d = np.ones(A.shape[0])
    for _ in range(iterations):  # row maxima of |D A D| from the stored entries
        m = np.ones(A.shape[0])
        m[nonempty] = np.maximum.reduceat(mag * d[rows] * d[A.indices], starts)
        m[m == 0] = 1.0
        d /= np.sqrt(m)
        if np.max(np.abs(m - 1.0)) <= tol:
            break
    return d


def condition_number(A: sp.spmatrix, factorized: Factorized | None = None) -> float:
    """Estimate of the 1-norm condition number ||A||_1 ||A^-1||_1 (Hager-Higham).

    ||A^-1||_1 comes from :func:`scipy.sparse.linalg.onenormest` with solves on
    the factorization (a few, not an inverse). ``A`` must be symmetric or a
    transposed factorization is made for the adjoint solves.
    """
    A = sp.csr_matrix(A, dtype=float)
    F = Factorized(A) if factorized is None else factorized
    asym = abs(A - A.T).max() if A.nnz else 0.0
    FT = F if asym <= 1e-12 * abs(A).max() else Factorized(A.T)
    inv = spla.LinearOperator(A.shape, matvec=F.solve, rmatvec=FT.solve,
                              matmat=F.solve, rmatmat=FT.solve, dtype=float)
    norm_inv = spla.onenormest(inv)
    return float(spla.norm(A, 1) * norm_inv)


@dataclass(frozen=True)
class KrylovResult:
    """Solutions of :func:`preconditioned_solve` and what they cost."""

    x: np.ndarray
    iterations: list[int]  # GMRES iterations per right-hand side (one preconditioner solve each)
    residuals: list[float]  # final relative residual ||D (b - A x)|| / ||D b|| per column


def preconditioned_solve(A: sp.spmatrix, preconditioner: Factorized, b: np.ndarray,
                         x0: np.ndarray | None = None, rtol: float = 1e-11,
                         maxiter: int = 200) -> KrylovResult:
    """Solve ``A x = b`` by GMRES, preconditioned by the factorization of a nearby matrix.

    The iteration runs on the scaled system ``(D A D) y = D b``, x = D y, with the
    preconditioner's scaling D (:attr:`Factorized.scale`), so that its residual weighs
    blocks of very different units (metres and pascals in the solid) alike; the
    preconditioner is applied on the right, so ``rtol`` bounds the true scaled residual.
    When ``A`` and the preconditioner's matrix differ by a perturbation that is small
    relative to either, a few iterations suffice.

    Parameters
    ----------
    A : sparse matrix
    preconditioner : Factorized
        Of a matrix close to ``A`` (same shape).
    b : ndarray, (n,) or (n, k)
    x0 : ndarray, optional
        Initial guesses, shaped like ``b`` (a reduced basis's prediction, say).
    rtol : float
        Relative residual of the scaled system at which each column stops.
    maxiter : int
        Largest number of iterations per column.

    Raises
    ------
    RuntimeError
        When a column does not reach ``rtol`` in ``maxiter`` iterations.
    """
    A = sp.csr_matrix(A)
    b = np.asarray(b, dtype=float)
    single = b.ndim == 1
    B = b[:, None] if single else b
    X0 = None if x0 is None else (np.asarray(x0, dtype=float).reshape(B.shape))
    d = preconditioner.scale
    n = A.shape[0]
    S = preconditioner.scaled(A)

    def apply_m(c: np.ndarray) -> np.ndarray:  # (D A0 D)^-1 c = D^-1 A0^-1 D^-1 c
        return preconditioner.solve(c / d) / d

    M = spla.LinearOperator((n, n), matvec=apply_m, dtype=float)
    out = np.zeros_like(B)
    its, res = [], []
    for k in range(B.shape[1]):
        rhs = d * B[:, k]
        norm = np.linalg.norm(rhs)
        if norm == 0:
            its.append(0)
            res.append(0.0)
            continue
        y0 = None if X0 is None else X0[:, k] / d
        count = [0]
        y, info = _gmres_right(S, M, rhs, y0, rtol, maxiter, count)
        r = float(np.linalg.norm(rhs - S @ y) / norm)
        if info != 0 or r > 10 * rtol:
            raise RuntimeError(f"GMRES did not reach rtol {rtol:g} in {maxiter} iterations "
                               f"(relative residual {r:.1e})")
        out[:, k] = d * y
        its.append(count[0])
        res.append(r)
    return KrylovResult(out[:, 0] if single else out, its, res)


def _gmres_right(S, M, rhs, y0, rtol, maxiter, count):
    """Right-preconditioned GMRES: S M z = rhs - S y0, y = y0 + M z (its true residual)."""
    r0 = rhs if y0 is None else rhs - S @ y0

    def matvec(z):
        return S @ M.matvec(z)

    def step(_):
        count[0] += 1

    SM = spla.LinearOperator(S.shape, matvec=matvec, dtype=float)
    z, info = spla.gmres(SM, r0, rtol=0.0, atol=rtol * np.linalg.norm(rhs), restart=maxiter,
                         maxiter=1, callback=step, callback_type="pr_norm")
    y = M.matvec(z) if y0 is None else y0 + M.matvec(z)
    return y, info
