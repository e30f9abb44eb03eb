r"""Offline stage of the reduced-order operator: greedy basis, affine pieces, error-bound data.

The full-order operator (:class:`~bayesart.operators.FullOrderOperator`,
Stokes flow or no flow) has loads proportional to one waveform w(t): the wall
load at t_j is w_j f_1. Its prediction is then, exactly,

    a     = A(theta)^-1 f_1,            b_i = A(theta)^-1 P_i a,
    u_j   = w_j a + sum_i s_ij b_i,      v_j = w_j v0_1 + sum_m M_m (sum_i c_mij z_i),

with z = (a, b_1, ...), P_i the first-order corrections of the wall load as the
wall moves (the follower pressure -D, or the mesh-derivative force and the
viscous force of the wall's velocity), M_m linear maps from a wall
displacement to the velocity at the points (mesh derivative, transpiration
by the wall's velocity, transpiration by the base flow's gradient) and s, c
numbers built from w_j and dw_j. The reduced operator keeps this structure on
a basis V of the solid's free dofs, orthonormal in the energy inner product of
the reference modulus field (G_0 in the wall): every piece is projected once.

The basis is built greedily: at each step the candidate of a training grid
with the largest a-posteriori bound on the relative energy error of ``a`` is
solved at full order, and ``a`` and the ``b_i`` there join the basis.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from ..linalg import Factorized
from ..operators.full import FullOrderOperator, waveform_second_derivative
from ..physics.flow import FlowSolution
from .affine import AffineSolid, stiffening_eim

__all__ = ["DEFAULT_BOX", "OfflineResult", "build_offline", "training_grid"]

DEFAULT_BOX = {"G_s": (3e6, 1.5e7), "alpha": (0.2, 10.0)}  # Pa; per length_unit^2
EIM_TOL = 1e-8


@dataclass
class OfflineResult:
    """Arrays of the reduced operator (all NumPy, saved as ``.npz``) and the build report."""

    arrays: dict[str, np.ndarray]
    report: dict


def training_grid(parameters: tuple[str, ...], box: dict[str, tuple[float, float]],
                  n: int) -> np.ndarray:
    """Tensor grid of ``n`` points per free parameter (G_s linear, alpha log-spaced)."""
    axes = [np.linspace(*box[k], n) if k == "G_s" else np.geomspace(*box[k], n)
            for k in parameters]
    mesh = np.meshgrid(*axes, indexing="ij")
    return np.column_stack([m.ravel() for m in mesh])


class _Structure:
    """The full-order operator's pieces as linear maps on the solid's free dofs."""

    def __init__(self, op: FullOrderOperator):
        self.op = op
        solid = op.solid
        self.nf = solid.sizes[0]
        w, dw = op.waveform
        self.f1 = op.loads[:, 0] / w[0]
        if not np.allclose(op.loads, np.outer(self.f1, w), rtol=1e-12, atol=0):
            raise ValueError("the reduced operator needs wall loads proportional to the "
                             "waveform (`blood.model` = 'stokes' or no velocity points)")
        self.kind = "none" if op.flow is None else op.flow_perturbation
        if self.kind in ("none", "transpiration"):
            self.D1 = op.load_stiffness[0] / w[0]
            self.n_corrections = 1
            self.disp_coef = np.array([w, w**2])  # states a, b1
        else:
            self.D1 = op.load_stiffness[0] / w[0]  # pressure part, for the norm estimate
            self.n_corrections = 2
            # states a, b_p (the moved wall at pressure w: w^2), b_r (the wall's velocity: dw)
            self.disp_coef = np.array([w, w**2, dw])
        self.maps: list[str] = []
        self.vel_coef = np.zeros((0, self.n_corrections + 1, len(w)))
        if self.kind == "transpiration":
            self.maps = ["rate", "gradient"]
            c = np.zeros((2, 2, len(w)))
            c[0, 0], c[0, 1] = dw, 2 * w * dw  # transpiration by the wall's velocity
            c[1, 0], c[1, 1] = w**2, w**3  # by the base flow's gradient (it scales with w)
            self.vel_coef = c
        elif self.kind == "mesh-derivative":
            self.maps = ["mesh", "rate", "gradient"]
            c = np.zeros((3, 3, len(w)))
            d2w = waveform_second_derivative(op.scene, op.times)
            c[0, 0] = w**2
            # the wall's velocity: d/dt of the states' coefficients (w, w^2, dw)
            c[1, 0], c[1, 1], c[1, 2] = dw, 2 * w * dw, d2w
            # the base flow's gradient (it scales with w) times the correction u - w a
            c[2, 1], c[2, 2] = w**3, w * dw
            self.vel_coef = c
        if op.flow is not None:
            sc = op.scene.values["load"]
            self.p_unit = (sc["pressure_amplitude"], sc["pressure_amplitude"]
                           - sc["axial_pressure_drop"])
            self.base_unit = op.base_flow.velocity[0] / w[0]  # the base flow at p_unit
            self.v0 = op.C_v @ self.base_unit
            self.grad_scale = w[0]

    def full(self, v: np.ndarray) -> np.ndarray:
        """Free-dof vector as all displacement dofs."""
        u = np.zeros(self.op.solid.spaces.n_displacement)
        u[self.op.solid.free] = v
        return u

    def responses(self, v: np.ndarray, scale: float) -> dict[str, np.ndarray]:
        """Everything the reduced operator needs of one basis vector ``v`` (free dofs).

        ``scale`` brings ``v`` to the size of a physical wall displacement for
        the mesh derivative's finite difference (the result is per unit v).
        """
        op = self.op
        out = {"disp": op.C_u @ self.full(v)}
        if self.kind in ("none", "transpiration"):
            out["P0"] = -(self.D1 @ v)
        if op.flow is None:
            return out
        u = self.full(v)
        zero = np.zeros_like(u)
        rate_v, rate_p = op.perturbation_solution(0, zero, u)
        out["rate"] = op.C_v @ rate_v
        out["gradient"] = (op.C_v @ op.perturbation(0, u, zero)) / self.grad_scale
        if self.kind == "mesh-derivative":

            d = op.moving_lumen().wall_only(op.interface.to_flow(scale * u))
            dv, df = op.mesh_derivative(d, None, *self.p_unit, self.base_unit)
            out["mesh"] = dv.ravel() / scale
            out["P0"] = df / scale
            viscous = op.flow.wall_force(FlowSolution(rate_v, rate_p, 0.0, 0.0))
            out["P1"] = op.interface.to_solid(viscous)[op.solid.free]
        return out


def _orthonormalize(V: np.ndarray, s: np.ndarray, X: sp.csr_matrix, tol: float = 1e-9):
    """``s`` made X-orthogonal to the columns of V and X-normalized, and the norm of its new part.

    The vector is None when the part not in span(V) is below ``tol`` of ``s``.
    """
    norm0 = np.sqrt(s @ (X @ s))
    if norm0 == 0:
        return None, 0.0
    for _ in range(2):
        s = s - V @ (V.T @ (X @ s))
    norm = float(np.sqrt(s @ (X @ s)))
    return (None if norm <= tol * norm0 else s / norm), norm


def build_offline(op: FullOrderOperator, box: dict[str, tuple[float, float]], tol: float,
                  max_size: int = 150, n_train: int = 16,
                  progress: Callable[[str], None] | None = None) -> OfflineResult:
    """Greedy reduced basis and all projected pieces for ``op`` over ``box``.

    Parameters
    ----------
    op : FullOrderOperator
    box : dict
        Bounds of each free parameter (Pa; per length_unit^2).
    tol : float
        Target of the bound on the relative energy error of the displacement
        over the training grid.
    max_size : int
        Largest basis size.
    n_train : int
        Training grid points per free parameter.
    progress : callable, optional
        Called with a line of text after each greedy step.
    """
    start = time.perf_counter()
    say = progress or (lambda s: None)
    sc = op.scene
    unit2 = sc.unit**2
    st = _Structure(op)
    solid, nf = op.solid, st.nf
    G_0 = sc.values["wall.shear_modulus"]["G_0"]
    alpha_free = "alpha" in op.parameters
    eim = None
    eim_error = 0.0
    if alpha_free:
        lo, hi = box["alpha"]
        eim = stiffening_eim(solid, (lo / unit2, hi / unit2), tol=EIM_TOL)
        aff = AffineSolid(solid, eim)
        check = np.geomspace(lo, hi, 2001) / unit2
        d2 = aff.d2.ravel()
        g = np.exp(-np.outer(d2, check))
        approx = eim.approximate(g[eim.points])
        eim_error = float(np.max(np.abs(g - approx)))
        magic_d2 = d2[eim.points]
        eim_B = eim.basis[eim.points]
    else:
        aff = AffineSolid(solid, None)
        magic_d2, eim_B = np.zeros(0), np.ones((1, 1))
    say(f"affine solid: {aff.n_terms} term(s), EIM error {eim_error:.1e}")
    pattern = solid.pattern

    def block(data):
        A = sp.csr_matrix((data, pattern.indices, pattern.indptr), shape=pattern.shape)
        return A[:nf, :nf].tocsr()

    Kq = [block(aff.base_data)] + [block(t) for t in aff.terms]
    X = Kq[0]
    reference = Factorized(sp.csr_matrix((aff.base_data, pattern.indices, pattern.indptr),
                                         shape=pattern.shape), symmetric=True)

    def riesz(R: np.ndarray) -> np.ndarray:
        rhs = np.zeros((pattern.shape[0], R.shape[1]))
        rhs[:nf] = R
        return reference.solve(rhs)[:nf]

    Q = len(Kq)
    nb = st.n_corrections
    # Gram matrix of the residual's pieces: functionals g_n (f, K_q v_k, P_i v_k) against
    # their Riesz representers z_n = X^-1 g_n, grown as the basis grows
    V = np.zeros((nf, 0))
    resp: dict[str, list[np.ndarray]] = {}
    functionals = [st.f1]
    representers = [riesz(st.f1[:, None])[:, 0]]
    labels = [("f", -1, -1)]
    gram = np.array([[functionals[0] @ representers[0]]])
    KV: list[list[np.ndarray]] = [[] for _ in range(Q)]
    size_peak = None
    train = training_grid(op.parameters, box, n_train)
    history = []
    chosen = []

    def coefficients(theta):
        p = dict(zip(op.parameters, theta, strict=True))
        Gs = p.get("G_s", sc.values["wall.shear_modulus"]["G_s"])
        al = p.get("alpha", sc.values["wall.shear_modulus"]["alpha"]) / unit2
        e = (np.linalg.solve(eim_B, np.exp(-al * magic_d2)) if alpha_free else np.ones(1))
        return np.concatenate([[1.0], (Gs - G_0) * e]), Gs

    theta = np.array([np.sqrt(lo * hi) if k == "alpha" else 0.5 * (lo + hi)
                      for k, (lo, hi) in ((k, box[k]) for k in op.parameters)])
    def add(v, size_peak):
        nonlocal V
        V = np.column_stack([V, v])
        k = V.shape[1] - 1
        r = st.responses(v, size_peak / np.max(np.abs(v)))
        for key, val in r.items():
            resp.setdefault(key, []).append(val)
        for q in range(Q):
            KV[q].append(Kq[q] @ v)
            functionals.append(KV[q][-1])
            labels.append(("K", q, k))
        for i in range(nb):
            functionals.append(r[f"P{i}"])
            labels.append(("P", i, k))

    while True:
        # --- full-order snapshot at theta --------------------------------------
        full_theta = dict(zip(op.parameters, theta, strict=True))
        A = solid.system(op.shear_modulus(full_theta))
        fact = Factorized(A, symmetric=True)  # the solid's saddle point is symmetric

        def solve(R, fact=fact):
            rhs = np.zeros((pattern.shape[0], R.shape[1]))
            rhs[:nf] = R
            return fact.solve(rhs)[:nf]

        a = solve(st.f1[:, None])[:, 0]
        if size_peak is None:
            size_peak = float(np.max(np.abs(a))) * 2.0  # peak load: w = 2
        chosen.append(theta.tolist())
        added = 0
        n_old = len(functionals)

        v, _ = _orthonormalize(V, a, X)
        if v is not None:
            add(v, size_peak)
            added += 1
        # the corrections' loads P_i a from the basis vectors' responses (all linear in a;
        # a lies in the span now), then b_i = A^-1 P_i a: only the part of b_i that matters at
        # the target joins the basis (b_i enters the displacement with a factor ~ |a| / R)
        coords = V.T @ (X @ a)
        norm_a = float(np.sqrt(a @ (X @ a)))
        loads = [np.column_stack(resp[f"P{i}"]) @ coords for i in range(nb)]
        for b in solve(np.column_stack(loads)).T:
            v, rest = _orthonormalize(V, b, X)
            if v is not None and rest > 0.1 * tol * norm_a:
                add(v, size_peak)
                added += 1
        fact.free()
        if added:
            z_new = riesz(np.column_stack(functionals[n_old:]))
            representers.extend(z_new.T)
            cross = np.column_stack(functionals).T @ z_new  # (n, n_new)
            n = len(functionals)
            grown = np.zeros((n, n))
            grown[:n_old, :n_old] = gram
            grown[:, n_old:] = cross
            grown[n_old:, :n_old] = cross[:n_old].T
            gram = 0.5 * (grown + grown.T)
        arrays = _assemble(st, V, KV, resp, labels, gram, nb, Q)
        # --- bound over the training grid ---------------------------------------
        bounds = np.array([_energy_bound(arrays, *coefficients(t), G_0, eim_error)
                           for t in train])
        worst = int(np.argmax(bounds))
        history.append(float(bounds[worst]))
        say(f"basis {V.shape[1]:3d} (+{added}): max relative energy bound {bounds[worst]:.2e} "
            f"[{time.perf_counter() - start:.0f} s]")
        if bounds[worst] <= tol or V.shape[1] + nb + 1 > max_size or added == 0:
            break
        theta = train[worst]
    arrays.update(_output_norms(op, st, reference, nf))
    arrays["gamma"] = _correction_norms(st, arrays, V, X, riesz)
    reference.free()
    if "mesh" in st.maps:  # estimate: the gradient map's norm times the largest ratio seen
        M = arrays["M"]
        i, g = st.maps.index("mesh"), st.maps.index("gradient")
        ratio = np.max(np.linalg.norm(M[i], axis=0) / np.linalg.norm(M[g], axis=0))
        arrays["sigma_v"][i] = arrays["sigma_v"][g] * ratio
    arrays.update({
        "eim_B": eim_B, "eim_d2": magic_d2, "eim_error": np.array(eim_error),
        "G_0": np.array(G_0), "w": op.waveform[0], "dw": op.waveform[1], "times": op.times,
        "displacement_points": op.displacement_points, "velocity_points": op.velocity_points,
        "disp_coef": st.disp_coef, "vel_coef": st.vel_coef,
        "maps": np.array(st.maps, dtype="U16"), "kind": np.array(st.kind),
        "v0": st.v0 if op.flow is not None else np.zeros(0),
        "V": V, "training_theta": train, "chosen_theta": np.array(chosen),
        "greedy_history": np.array(history),
    })
    report = {"basis_size": int(V.shape[1]), "eim_terms": int(aff.n_terms if alpha_free else 0),
              "eim_error": eim_error, "training_bound": history[-1],
              "greedy_steps": len(history), "offline_build_s": time.perf_counter() - start,
              "full_order_setup_s": op.setup_time_s}
    return OfflineResult(arrays, report)


def _assemble(st, V, KV, resp, labels, gram, nb, Q) -> dict:
    """Projected matrices, and the Gram matrix ordered [f | K_0 V | ... | P_0 V | ...]."""
    A_q = np.array([V.T @ np.column_stack(cols) for cols in KV])
    A_q = 0.5 * (A_q + A_q.transpose(0, 2, 1))  # symmetric to round-off; make it exact
    P = np.array([V.T @ np.column_stack(resp[f"P{i}"]) for i in range(nb)])
    out = {"A_base": A_q[0], "A_terms": A_q[1:], "f": V.T @ st.f1, "P": P,
           "Cu": np.column_stack(resp["disp"])}
    if st.maps:
        out["M"] = np.array([np.column_stack(resp[m]) for m in st.maps])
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


def _energy_bound(arrays, c, Gs, G_0, eim_error) -> float:
    """Bound on the relative energy error of ``a`` at the coefficients ``c``."""
    A = arrays["A_base"] + np.tensordot(c[1:], arrays["A_terms"], 1)
    a = np.linalg.solve(A, arrays["f"])
    r = len(a)
    Q = len(c)
    w = np.zeros(arrays["gram"].shape[0])
    w[0] = 1.0
    w[1:1 + Q * r] = -np.outer(c, a).ravel()
    res2 = max(float(w @ arrays["gram"] @ w), 0.0)
    beta = min(1.0, Gs / G_0)
    norm = np.linalg.norm(a)
    return (np.sqrt(res2) + abs(Gs - G_0) / G_0 * eim_error * norm) / beta / norm


def _output_norms(op: FullOrderOperator, st: _Structure, reference: Factorized, nf: int,
                  iterations: int = 40) -> dict:
    """Norms of the output maps from the energy norm (on the constrained space) to l2.

    sigma_u^2 = lambda_max(C_u X^-1 C_u^T), by Lanczos (scipy ``eigsh``) with the
    reference saddle-point solve as X^-1. The velocity maps (transpiration) are
    handled the same way with their adjoints; the mesh derivative, whose
    adjoint is not formed, takes the norm of the base-flow gradient map times
    the largest ratio of the two seen on the basis vectors (an estimate).
    """
    import scipy.sparse.linalg as spla

    N = reference.shape[0]

    def xinv(g):
        rhs = np.zeros(N)
        rhs[:nf] = g
        return reference.solve(rhs)[:nf]

    def top(apply, apply_t, n_out):
        op_ = spla.LinearOperator((n_out, n_out), matvec=lambda y: apply(xinv(apply_t(y))),
                                  dtype=float)
        if n_out == 0:
            return 0.0
        if n_out <= 3:
            M = np.column_stack([op_.matvec(e) for e in np.eye(n_out)])
            return float(np.sqrt(max(np.linalg.eigvalsh(0.5 * (M + M.T)).max(), 0.0)))
        lam = spla.eigsh(op_, k=1, which="LA", maxiter=iterations * 10, tol=1e-6,
                         return_eigenvectors=False)
        return float(np.sqrt(max(lam[0], 0.0)))

    Cu = op.C_u[:, op.solid.free].tocsr()
    out = {"sigma_u": np.array(top(lambda v: Cu @ v, lambda y: Cu.T @ y, Cu.shape[0])),
           "sigma_v": np.zeros(0)}
    if not st.maps:
        return out
    sig = {}
    for name in ("rate", "gradient"):
        fwd, adj = _transpiration_maps(op, name, st.grad_scale)
        sig[name] = top(fwd, adj, op.C_v.shape[0])
    out["sigma_v"] = np.array([sig[m] if m in sig else np.nan for m in st.maps])
    return out


def _transpiration_maps(op: FullOrderOperator, name: str, grad_scale: float):
    """Free solid dofs -> velocity at the points, and its adjoint, for one transpiration map."""
    flow, it = op.flow, op.interface
    lu, lift, keep = op.base_flow.solvers[0]
    nodes = op.wall_nodes
    nfree = len(flow.free)
    grad = op.base_flow.wall_gradient[0] / grad_scale  # (n_wall, 3, 3)
    free_s = op.solid.free

    def wall_values(v):
        u = np.zeros(op.solid.spaces.n_displacement)
        u[free_s] = v
        d = it.to_flow(u).reshape(-1, 3)[nodes]
        return d if name == "rate" else -np.einsum("nij,nj->ni", grad, d)

    def fwd(v):
        g = np.zeros(flow.u.N)
        g.reshape(-1, 3)[nodes] = wall_values(v)
        x = lu.solve(-(lift @ g[flow.fixed]))
        v1 = g.copy()
        v1[flow.free] = x[:nfree]
        return op.C_v @ v1

    def adj(y):
        t = op.C_v.T @ y
        rhs = np.zeros(len(keep))
        rhs[:nfree] = t[flow.free]
        lam = lu.solve(rhs, trans="T")
        gf = -(lift.T @ lam)
        g = t.copy()
        g[flow.free] = 0.0
        g[flow.fixed] += gf
        gn = g.reshape(-1, 3)[nodes]
        if name != "rate":
            gn = -np.einsum("nij,ni->nj", grad, gn)
        full = np.zeros(flow.u.N)
        full.reshape(-1, 3)[nodes] = gn
        return it.to_solid(full)[free_s]

    return fwd, adj


def _correction_norms(st: _Structure, arrays: dict, V: np.ndarray, X: sp.csr_matrix, riesz,
                      iterations: int = 15) -> np.ndarray:
    """Estimates of ||P_i||, from the energy norm to its dual on the constrained space.

    For the follower pressure -D_1 by power iteration on X^-1 D^T X^-1 D. The
    mesh-derivative force takes that norm times the largest ratio
    ||P_0 v_k|| / ||D_1 v_k|| over the basis vectors; the viscous force of the
    wall's velocity ten times the largest ||P_1 v_k|| (both estimates).
    """
    D = st.D1
    nf = D.shape[0]

    v = riesz(np.random.default_rng(0).standard_normal((nf, 1)))[:, 0]
    lam = 0.0
    for _ in range(iterations):
        v = v / np.sqrt(v @ (X @ v))
        zd = riesz((D @ v)[:, None])[:, 0]
        lam = float((D @ v) @ zd)
        v = riesz((D.T @ zd)[:, None])[:, 0]
    norm_D = np.sqrt(max(lam, 0.0))
    gram = arrays["gram"]
    r = V.shape[1]
    start = 1 + (1 + len(arrays["A_terms"])) * r
    diag = np.clip(np.diag(gram), 0, None)
    p_norms = [np.sqrt(diag[start + i * r:start + (i + 1) * r]) for i in range(st.n_corrections)]
    if st.kind in ("none", "transpiration"):
        return np.array([max(norm_D, float(np.max(p_norms[0])))])
    DV = D @ V
    zd = riesz(DV)
    d_norms = np.sqrt(np.clip(np.einsum("ik,ik->k", DV, zd), 1e-300, None))
    return np.array([norm_D * max(1.0, float(np.max(p_norms[0] / d_norms))),
                     10.0 * float(np.max(p_norms[1]))])
