"""Locating points in a (curved) tetrahedral mesh and sampling fields there.

Each point is located once: candidate elements from a k-d tree of element
centroids, the reference coordinates by Newton's method on the element's
isoparametric map, and the element accepted when the reference coordinates
lie in the reference tetrahedron. The result is a sparse observation matrix
that maps the dofs of a vector P2 field to its values at the points.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree
from skfem.element import ElementVector

__all__ = ["gradient_observation_matrix", "locate_points", "observation_matrix"]

INSIDE_TOL = 1e-9


def _reference_coordinates(mapping, x: np.ndarray, cells: np.ndarray, iterations: int = 20):
    """Newton for X with F_cell(X) = x, for each (point, cell) pair; X shape (3, n)."""
    X = np.full((3, len(cells), 1), 0.25)
    xx = x[:, :, None]
    for _ in range(iterations):
        F = mapping.F(X, tind=cells)
        dX = np.einsum("ijkl,jkl->ikl", mapping.invDF(X, tind=cells), xx - F)
        X = X + dX
        if np.max(np.abs(dX)) < 1e-13:
            break
    return X[:, :, 0]


def _inside(X: np.ndarray, tol: float = INSIDE_TOL) -> np.ndarray:
    return (X[0] >= -tol) & (X[1] >= -tol) & (X[2] >= -tol) & (1 - X.sum(axis=0) >= -tol)


def locate_points(mesh, mapping, x: np.ndarray, what: str = "point",
                  candidates: int = 12) -> tuple[np.ndarray, np.ndarray]:
    """Element and reference coordinates of each point.

    Parameters
    ----------
    mesh : skfem.MeshTet1 or MeshTet2
    mapping : skfem mapping of ``mesh``
    x : ndarray, shape (n, 3)
        Points, m.
    what : str
        How to name the points in an error ("velocity point", ...).
    candidates : int
        Nearest element centroids tried first; the rest only when needed.

    Returns
    -------
    cells : ndarray, shape (n,)
    X : ndarray, shape (3, n)
        Reference coordinates.

    Raises
    ------
    ValueError
        For a point outside the mesh, naming its index and coordinates.
    """
    x = np.asarray(x, dtype=float)
    if x.ndim != 2 or x.shape[1] != 3:
        raise ValueError(f"points must have shape (n, 3), but got {x.shape}")
    x = x.T  # skfem's convention inside: (3, n)
    if not np.all(np.isfinite(x)):
        bad = int(np.argwhere(~np.isfinite(x).all(axis=0))[0, 0])
        raise ValueError(f"{what} {bad} is not finite: {x[:, bad].tolist()}")
    n = x.shape[1]
    cells = np.full(n, -1, dtype=np.int64)
    X = np.zeros((3, n))
    if n == 0:
        return cells, X
    centroids = mesh.p[:, mesh.t].mean(axis=1).T
    tree = cKDTree(centroids)
    k = min(candidates, mesh.nelements)
    _, near = tree.query(x.T, k=k)
    near = near.reshape(n, k)
    for j in range(k):
        todo = np.nonzero(cells < 0)[0]
        if len(todo) == 0:
            break
        c = near[todo, j]
        Xj = _reference_coordinates(mapping, x[:, todo], c)
        ok = _inside(Xj)
        cells[todo[ok]] = c[ok]
        X[:, todo[ok]] = Xj[:, ok]
    todo = np.nonzero(cells < 0)[0]
    if len(todo):  # a last, exhaustive look among the elements near each point
        radius = np.max(np.linalg.norm(mesh.p[:, mesh.t[0]] - centroids.T, axis=0)) * 2
        for i in todo:
            c = np.array(tree.query_ball_point(x[:, i], radius), dtype=np.int64)
            if len(c):
                Xi = _reference_coordinates(mapping, np.repeat(x[:, i:i + 1], len(c), 1), c)
                ok = np.nonzero(_inside(Xi))[0]
                if len(ok):
                    cells[i], X[:, i] = c[ok[0]], Xi[:, ok[0]]
                    continue
            where = ", ".join(f"{v:.6g}" for v in x[:, i])
            raise ValueError(f"{what} {i} at [{where}] m lies outside its subdomain")
    return cells, X


def observation_matrix(basis, x: np.ndarray, what: str = "point",
                       located: tuple[np.ndarray, np.ndarray] | None = None) -> sp.csr_matrix:
    """Sparse matrix that evaluates a field of ``basis`` at the points ``x`` (n, 3), m.

    For a vector basis the rows are ordered point-major: row ``3 i + a`` is
    component ``a`` at point ``i``; for a scalar basis row ``i`` is point ``i``.
    ``located``: the points' cells and reference coordinates, when
    :func:`locate_points` has found them already.
    """
    cells, X = located if located is not None else locate_points(basis.mesh, basis.mapping,
                                                                 x, what)
    n = len(cells)
    Xq = X[:, :, None]
    comp = basis.elem.dim if isinstance(basis.elem, ElementVector) else 1
    rows, cols, vals = [], [], []
    for k in range(basis.Nbfun):
        phi = np.asarray(basis.elem.gbasis(basis.mapping, Xq, k, tind=cells)[0])
        phi = phi.reshape(comp, n) if comp > 1 else phi.reshape(1, n)
        dofs = basis.element_dofs[k, cells]
        for a in range(comp):
            nz = phi[a] != 0.0
            rows.append(comp * np.nonzero(nz)[0] + a)
            cols.append(dofs[nz])
            vals.append(phi[a, nz])
    return sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                         shape=(comp * n, basis.N))


def gradient_observation_matrix(basis, x: np.ndarray, what: str = "point",
                                located: tuple[np.ndarray, np.ndarray] | None = None
                                ) -> sp.csr_matrix:
    """Sparse matrix that evaluates the gradient of a vector field of ``basis`` at ``x`` (n, 3).

    Row ``9 i + 3 a + b`` is d(component a)/d(x_b) at point ``i``, taken in the
    element that contains the point (the one :func:`observation_matrix` uses).
    ``located`` as in :func:`observation_matrix`.
    """
    cells, X = located if located is not None else locate_points(basis.mesh, basis.mapping,
                                                                 x, what)
    n = len(cells)
    Xq = X[:, :, None]
    rows, cols, vals = [], [], []
    for k in range(basis.Nbfun):
        g = np.asarray(basis.elem.gbasis(basis.mapping, Xq, k, tind=cells)[0].grad)
        g = g.reshape(3, 3, n)
        dofs = basis.element_dofs[k, cells]
        for a in range(3):
            for b in range(3):
                nz = g[a, b] != 0.0
                rows.append(9 * np.nonzero(nz)[0] + 3 * a + b)
                cols.append(dofs[nz])
                vals.append(g[a, b, nz])
    return sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                         shape=(9 * n, basis.N))
