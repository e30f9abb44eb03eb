r"""The full-order operator as the reduced operator sees it, and the outputs of a basis.

:class:`Structure` presents a :class:`~bayesart.operators.FullOrderOperator` whose loads
follow one waveform w(t) as linear maps on the solid's free dofs: the unit load, the
correction loads P_i of a wall displacement, and the flow fields of the velocity maps
(transpiration by the wall's velocity and by the base flow's gradient, and the mesh
derivative with its mesh motion). None of this depends on the measurement points or
times, so a reduced basis built once serves every point set: :func:`output_arrays`
reads a basis's fields at the operator's points and times,

    C_u V,   M_m = C_v F_m  (mesh: C_v F - grad v0(x) . C_v F_motion),   v0 = C_v v0_1,

with the time coefficients of the waveform at the times and the output norms of the
error bound at these points.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse.linalg as spla

from ..linalg import Factorized
from ..operators.full import FullOrderOperator, eulerian_change, waveform_second_derivative
from ..physics.flow import FlowSolution

__all__ = ["FIELD_MAPS", "OUTPUT_FIELDS", "Structure", "output_arrays"]

# the basis arrays that depend on the points and times: recomputed for a new point set
OUTPUT_FIELDS = ("Cu", "M", "v0", "disp_coef", "vel_coef", "sigma_u", "sigma_v", "w", "dw",
                 "times", "displacement_points", "velocity_points")
FIELD_MAPS = ("rate", "gradient", "mesh")


class Structure:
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
            ld = op.scene.config.load
            self.p_unit = (ld.pressure_amplitude, ld.pressure_amplitude - ld.axial_pressure_drop)
            self.base_unit = op.base_flow.velocity[0] / w[0]  # the base flow at p_unit
            self.grad_scale = w[0]

    def full(self, v: np.ndarray) -> np.ndarray:
        """Free-dof vector as all displacement dofs."""
        u = np.zeros(self.op.solid.spaces.n_displacement)
        u[self.op.solid.free] = v
        return u

    def responses(self, v: np.ndarray, scale: float) -> dict[str, np.ndarray]:
        """The corrections' loads and the flow fields of one basis vector ``v`` (free dofs).

        ``P0``, ``P1``: the correction loads (solid free dofs); ``rate``, ``gradient``,
        ``mesh`` and ``mesh_motion``: the flow fields (velocity dofs) of the velocity maps,
        which :func:`output_arrays` reads at the points. ``scale`` brings ``v`` to the
        size of a physical wall displacement before the mesh derivative (which is exact and
        linear: the scale only keeps its numbers at a physical size; the results are per
        unit v).
        """
        op = self.op
        out = {}
        if self.kind in ("none", "transpiration"):
            out["P0"] = -(self.D1 @ v)
        if op.flow is None:
            return out
        u = self.full(v)
        zero = np.zeros_like(u)
        rate_v, rate_p = op.perturbation_solution(0, zero, u)
        out["rate"] = rate_v
        out["gradient"] = op.perturbation(0, u, zero) / self.grad_scale
        if self.kind == "mesh-derivative":
            d = op.moving_lumen().wall_only(op.interface.to_flow(scale * u))
            dv, motion, df = op.mesh_derivative_fields(d, *self.p_unit)
            out["mesh"], out["mesh_motion"] = dv / scale, motion / scale
            out["P0"] = df / scale
            viscous = op.flow.wall_force(FlowSolution(rate_v, rate_p, 0.0, 0.0))
            out["P1"] = op.interface.to_solid(viscous)[op.solid.free]
        return out


def output_arrays(st: Structure, V: np.ndarray, fields: np.ndarray, motion: np.ndarray,
                  reference: Factorized | None = None) -> dict[str, np.ndarray]:
    """The output arrays (:data:`OUTPUT_FIELDS`) of a basis at ``st.op``'s points and times.

    Parameters
    ----------
    st : Structure
        Of the full-order operator at the points and times wanted.
    V : ndarray, (n_free, r)
        The basis.
    fields : ndarray, (n_maps, N_flow, r)
        The flow fields of the velocity maps ``st.maps`` for each basis vector.
    motion : ndarray, (N_flow, r)
        The mesh motion of the mesh-derivative map (empty without it).
    reference : Factorized, optional
        The reference solid's factorization (factorized here when not given).
    """
    op = st.op
    nf = st.nf
    own = reference is None
    if own:
        solid = op.solid
        G_0 = op.scene.config.wall.shear_modulus.G_0
        reference = Factorized(solid.system(solid.shear_modulus({"G_s": G_0})), symmetric=True)
    out = {"Cu": np.ascontiguousarray(op.C_u[:, op.solid.free] @ V),
           "M": np.zeros((0, 0, V.shape[1])), "v0": np.zeros(0),
           "disp_coef": st.disp_coef, "vel_coef": st.vel_coef,
           "w": op.waveform[0], "dw": op.waveform[1], "times": op.times,
           "displacement_points": op.displacement_points,
           "velocity_points": op.velocity_points}
    if st.maps:
        maps = []
        for i, name in enumerate(st.maps):
            if name == "mesh":
                maps.append(eulerian_change(op.C_v, op.velocity_gradient_matrix, fields[i],
                                            motion, st.base_unit).reshape(-1, V.shape[1]))
            else:
                maps.append(op.C_v @ fields[i])
        out["M"] = np.array(maps)
        out["v0"] = op.C_v @ st.base_unit
    out.update(_output_norms(op, st, reference, nf))
    if own:
        reference.free()
    if "mesh" in st.maps:  # estimate: the gradient map's norm times the largest ratio seen
        M = out["M"]
        i, g = st.maps.index("mesh"), st.maps.index("gradient")
        ratio = np.max(np.linalg.norm(M[i], axis=0) / np.linalg.norm(M[g], axis=0))
        out["sigma_v"][i] = out["sigma_v"][g] * ratio
    return out


def _output_norms(op: FullOrderOperator, st: Structure, reference: Factorized, nf: int,
                  iterations: int = 40) -> dict:
    """Norms of the output maps from the energy norm (on the constrained space) to l2.

    sigma_u^2 = lambda_max(C_u X^-1 C_u^T), by Lanczos (scipy ``eigsh``) with the
    reference saddle-point solve as X^-1. The velocity maps (transpiration) are
    handled the same way with their adjoints; the mesh derivative, whose
    adjoint is not formed, takes the norm of the base-flow gradient map times
    the largest ratio of the two seen on the basis vectors (an estimate).
    """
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
        # six Lanczos vectors: 10 products on the default scene, against 21 with ARPACK's
        # default 20, for the same value to 1e-13
        lam = spla.eigsh(op_, k=1, which="LA", maxiter=iterations * 10, tol=1e-6,
                         ncv=min(n_out, 6), return_eigenvectors=False)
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


