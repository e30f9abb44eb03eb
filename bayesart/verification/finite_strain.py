r"""Finite-strain neo-Hookean solid: the full-order check of the small-strain model.

Mixed displacement-pressure, total Lagrangian, with the stored energy

    W(F, p) = G/2 (I_1 - 3) - G ln J - p (J - 1) - p^2 / (2 lambda)

(C10 = G/2, thesis eq. 3.5; the ln J term makes the reference state stress
free, and lambda = 2 G nu / (1 - 2 nu), infinite at nu = 0.5). The first
Piola-Kirchhoff stress is P = G (F - F^-T) - p J F^-T; linearized about
F = I it is 2 G eps(u) - p I, the model of :mod:`bayesart.physics.solid`.
The lumen pressure is a follower load: it acts on the deformed surface,
-p_l J F^-T N dA in the reference configuration. Newton's method with the
consistent tangent, load stepping, and step halving when Newton fails.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from skfem import BilinearForm, FacetBasis, LinearForm, asm
from skfem.helpers import ddot, det, grad, inv, mul, transpose

from ..linalg import solve_sparse
from ..physics.solid import SolidModel

__all__ = ["FiniteStrainResult", "kinematics", "solve_finite_strain", "tangent_uu_matrix"]


def _kinematics(w):
    """The kinematics of the forms' ``w``: computed once per assembly when given (``FinvT``)."""
    if "FinvT" in w:
        return tuple(np.asarray(w[k]) for k in ("FmFinvT", "Jm1", "FinvT"))
    return kinematics(w["uk"].grad)


def kinematics(H: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """F - F^-T, J - 1 and F^-T of H = grad u, the first two free of cancellation at small strain.

    F - F^-T = (H + H^T + H H^T) F^-T and J - 1 = tr H + ((tr H)^2 - tr(H H)) / 2 + det H.
    Subtracting O(1) numbers instead would leave a round-off floor of eps / strain in the
    residual.
    """
    F = H + np.eye(3).reshape(3, 3, 1, 1)
    FinvT = transpose(inv(F))
    trH = H[0, 0] + H[1, 1] + H[2, 2]
    Jm1 = trH + 0.5 * (trH**2 - ddot(H, transpose(H))) + det(H)
    FmFinvT = mul(H + transpose(H) + mul(H, transpose(H)), FinvT)
    return FmFinvT, Jm1, FinvT


def _dJFinvT(J, FinvT, dU):
    """Directional derivative of J F^-T in the direction of a displacement gradient dU."""
    return J * (ddot(FinvT, dU) * FinvT - mul(FinvT, mul(transpose(dU), FinvT)))


@LinearForm
def _residual_u(v, w):
    FmFinvT, Jm1, FinvT = _kinematics(w)
    P = w["G"] * FmFinvT - w["pk"] * (1.0 + Jm1) * FinvT
    return ddot(P, grad(v))


@LinearForm
def _residual_p(q, w):
    _, Jm1, _ = _kinematics(w)
    return -q * (Jm1 + w["c"] * w["pk"])


@BilinearForm
def _tangent_uu(du, v, w):
    _, Jm1, FinvT = _kinematics(w)
    J = 1.0 + Jm1
    dU = grad(du)
    dP = w["G"] * (dU + mul(FinvT, mul(transpose(dU), FinvT))) - w["pk"] * _dJFinvT(J, FinvT, dU)
    return ddot(dP, grad(v))


def tangent_uu_matrix(ub, G: np.ndarray, pk: np.ndarray, Jm1: np.ndarray, FinvT: np.ndarray,
                      chunk: int = 2000) -> sp.csr_matrix:
    """The matrix of :func:`_tangent_uu`, assembled with its fourth-order tensor at once.

    dP = A : dU with A_ijab = G d_ia d_jb + (G + p J) F^-T_ib F^-T_aj - p J F^-T_ij F^-T_ab,
    and the element matrices sum_q dx B_m : A : B_n over all pairs of basis functions in
    two tensor contractions per block of ``chunk`` elements (instead of one Python-level
    form evaluation per pair).
    """
    n_el = ub.nelems
    nb = ub.Nbfun
    pJ = np.asarray(pk) * (1.0 + Jm1)
    eye = np.eye(3)
    rows, cols, vals = [], [], []
    for start in range(0, n_el, chunk):
        e = slice(start, min(start + chunk, n_el))
        Fi, g, pj = FinvT[..., e, :], np.asarray(G)[e], pJ[e]
        A = (np.einsum("ia,jb,eq->ijabeq", eye, eye, g)
             + np.einsum("ibeq,ajeq,eq->ijabeq", Fi, Fi, g + pj)
             - np.einsum("ijeq,abeq,eq->ijabeq", Fi, Fi, pj))
        B = np.array([np.asarray(ub.basis[m][0].grad)[..., e, :] for m in range(nb)])
        ne, nq = B.shape[3], B.shape[4]
        # batched matrix products over the quadrature points: (A : B_n) then B_m . (A : B_n)
        Bq = B.reshape(nb, 9, ne, nq).transpose(2, 3, 0, 1)  # (e, q, nb, 9)
        Aq = A.reshape(9, 9, ne, nq).transpose(2, 3, 0, 1)  # (e, q, ij, ab)
        T = (Bq @ Aq.transpose(0, 1, 3, 2)) * ub.dx[e][:, :, None, None]  # (e, q, nb, ij)
        K = Bq.transpose(0, 2, 1, 3).reshape(ne, nb, nq * 9) @ \
            T.transpose(0, 1, 3, 2).reshape(ne, nq * 9, nb)  # (e, m, n)
        dofs = ub.element_dofs[:, e]  # (nb, n)
        rows.append(np.broadcast_to(dofs.T[:, :, None], K.shape).ravel())
        cols.append(np.broadcast_to(dofs.T[:, None, :], K.shape).ravel())
        vals.append(K.ravel())
    return sp.coo_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                         shape=(ub.N, ub.N)).tocsr()


@BilinearForm
def _tangent_up(dp, v, w):
    _, Jm1, FinvT = _kinematics(w)
    return -dp * (1.0 + Jm1) * ddot(FinvT, grad(v))


@BilinearForm
def _tangent_pp(dp, q, w):
    return -w["c"] * dp * q


@LinearForm
def _load_residual(v, w):
    _, Jm1, FinvT = _kinematics(w)
    t = (1.0 + Jm1) * np.einsum("ij...,j...->i...", FinvT, w.n)
    return w["pl"] * np.einsum("i...,i...->...", t, v)


@BilinearForm
def _load_tangent(du, v, w):
    _, Jm1, FinvT = _kinematics(w)
    dT = _dJFinvT(1.0 + Jm1, FinvT, grad(du))
    return w["pl"] * np.einsum("ij...,j...,i...->...", dT, w.n, v)


@dataclass(frozen=True)
class FiniteStrainResult:
    """Result of :func:`solve_finite_strain`.

    Attributes
    ----------
    displacement : ndarray
        Displacement dofs at the full load, m.
    pressure : ndarray
        Solid pressure dofs, Pa.
    lumen_pressure : float
        The load, Pa.
    load_steps : list of float
        Lumen pressures at which Newton converged.
    newton_iterations : list of int
        Iterations of each load step.
    newton_updates : list of list of float
        Relative size |du| / |u| of each Newton update, per load step.
    max_strain : float
        Largest principal Green-Lagrange strain (absolute) at the quadrature points.
    min_jacobian : float
        Smallest det F at the quadrature points (1 for an incompressible solid).
    wall_time_s : float
    """

    displacement: np.ndarray
    pressure: np.ndarray
    lumen_pressure: float
    load_steps: list[float]
    newton_iterations: list[int]
    newton_updates: list[list[float]]
    max_strain: float
    min_jacobian: float
    wall_time_s: float


def solve_finite_strain(
    model: SolidModel,
    G: np.ndarray,
    lumen_pressure: float,
    steps: int = 1,
    tol: float = 1e-10,
    max_iterations: int = 25,
    max_halvings: int = 8,
    follower: bool = True,
    start: FiniteStrainResult | None = None,
) -> FiniteStrainResult:
    """Solve the neo-Hookean solid of ``model`` under a lumen pressure.

    Parameters
    ----------
    model : SolidModel
        Its spaces, boundary conditions and constraints are used.
    G : ndarray, shape (E, Q)
        Shear modulus at the quadrature points, Pa.
    lumen_pressure : float
        Pa.
    steps : int
        Initial number of equal load steps (halved further when Newton fails).
    tol : float
        Newton stops when the update is below ``tol`` times the displacement.
    max_iterations : int
        Newton iterations per load step.
    max_halvings : int
        How often a failing load step may be halved.
    follower : bool
        The pressure acts on the deformed surface (True), or on the reference one (a dead
        load, the load of the small-strain model's right-hand side).
    start : FiniteStrainResult, optional
        A solution of the same solid under another pressure (and the same ``follower``):
        the load steps start there, from its state scaled to ``lumen_pressure``.

    Raises
    ------
    RuntimeError
        When Newton does not converge even after halving the load step
        ``max_halvings`` times; the message gives the load reached.
    """
    if steps < 1:
        raise ValueError(f"`steps` must be >= 1, but got {steps}")
    if not np.isfinite(lumen_pressure):
        raise ValueError(f"`lumen_pressure` must be finite, but got {lumen_pressure}")
    if start is not None and lumen_pressure < start.lumen_pressure:
        raise ValueError(f"`start` must be at a lower pressure than {lumen_pressure:g} Pa, "
                         f"but it is at {start.lumen_pressure:g} Pa")
    clock = time.perf_counter()
    ub, pb = model.spaces.u, model.spaces.p
    mesh = model.spaces.region.mesh
    fb = FacetBasis(mesh, ub.elem, facets=mesh.boundaries["lumen_surface"], intorder=4)
    nu = model.poisson
    c = np.where(nu < 0.5, (1 - 2 * nu) / (2 * np.maximum(nu, 1e-12)), 0.0)[:, None] / G
    free = model.free
    nf, npr = len(free), pb.N
    C = None if model.constraints is None else model.constraints[:, free]
    nc = 0 if C is None else C.shape[0]

    u = np.zeros(ub.N)
    p = np.zeros(npr)
    reached, loads, iterations, updates = 0.0, [], [], []
    if start is not None:  # the strain is nearly linear in the load: a close first guess
        scale = lumen_pressure / start.lumen_pressure
        u, p, reached = scale * start.displacement, scale * start.pressure, start.lumen_pressure
    step = (lumen_pressure - reached) / steps
    dead = None if follower else fb.interpolate(np.zeros(ub.N))
    halvings = 0
    while reached < lumen_pressure * (1 - 1e-12):
        target = min(lumen_pressure, reached + step)
        ok, u_new, p_new, history = _newton(u, p, target, ub, pb, fb, G, c, free, C, nf, npr, nc,
                                            tol, max_iterations, dead)
        if ok:
            u, p, reached = u_new, p_new, target
            loads.append(target)
            iterations.append(len(history))
            updates.append(history)
            continue
        halvings += 1
        if halvings > max_halvings:
            raise RuntimeError(
                f"the finite-strain solver did not converge: reached {reached:.4g} Pa of "
                f"{lumen_pressure:.4g} Pa after {max_halvings} load-step halvings"
            )
        step /= 2
    F = ub.interpolate(u).grad + np.eye(3).reshape(3, 3, 1, 1)
    Egl = 0.5 * (np.einsum("kiEQ,kjEQ->EQij", F, F) - np.eye(3))
    strain = float(np.max(np.abs(np.linalg.eigvalsh(Egl))))
    return FiniteStrainResult(
        displacement=u,
        pressure=p,
        lumen_pressure=float(lumen_pressure),
        load_steps=loads,
        newton_iterations=iterations,
        newton_updates=updates,
        max_strain=strain,
        min_jacobian=float(np.min(det(F))),
        wall_time_s=time.perf_counter() - clock,
    )


def _newton(u, p, pl, ub, pb, fb, G, c, free, C, nf, npr, nc, tol, max_iterations, dead=None):
    """Newton at lumen pressure ``pl`` from (u, p); ``dead``: the undeformed surface's state."""
    u, p = u.copy(), p.copy()
    history = []
    for _ in range(max_iterations):
        uk, pk = ub.interpolate(u), pb.interpolate(p)
        F = uk.grad + np.eye(3).reshape(3, 3, 1, 1)
        if not np.all(det(F) > 0):
            return False, u, p, history
        fuk = fb.interpolate(u) if dead is None else dead
        # the kinematics once per iteration, not once per pair of basis functions
        kin = dict(zip(("FmFinvT", "Jm1", "FinvT"), kinematics(uk.grad), strict=True))
        fkin = dict(zip(("FmFinvT", "Jm1", "FinvT"), kinematics(fuk.grad), strict=True))
        kw = dict(uk=uk, pk=pk, G=G, c=c, **kin)
        Ru = asm(_residual_u, ub, **kw) + asm(_load_residual, fb, uk=fuk, pl=pl, **fkin)
        Rp = asm(_residual_p, pb, **kw)
        Kuu = tangent_uu_matrix(ub, G, pk, kin["Jm1"], kin["FinvT"])
        if dead is None:  # a follower load's own stiffness
            Kuu = Kuu + asm(_load_tangent, fb, uk=fuk, pl=pl, **fkin)
        Kup = asm(_tangent_up, pb, ub, **kw)  # rows: u tests, columns: p trials
        Kpp = asm(_tangent_pp, pb, c=c)
        Kuu, Kup = Kuu.tocsr()[free][:, free], Kup.tocsr()[free]
        blocks = [[Kuu, Kup], [Kup.T, Kpp]]
        rhs = [-Ru[free], -Rp]
        if C is not None:
            blocks = [[Kuu, Kup, C.T], [Kup.T, Kpp, None], [C, None, None]]
            rhs.append(-(C @ u[free]))
        A = sp.bmat(blocks, format="csr")
        try:
            dx = solve_sparse(A, np.concatenate(rhs))
        except FloatingPointError:
            return False, u, p, history
        du = np.zeros_like(u)
        du[free] = dx[:nf]
        u += du
        p += dx[nf:nf + npr]
        if not np.all(np.isfinite(u)):
            return False, u, p, history
        history.append(float(np.linalg.norm(du) / max(np.linalg.norm(u), 1e-300)))
        if history[-1] <= tol:
            return True, u, p, history
    return False, u, p, history
