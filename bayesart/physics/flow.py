r"""Blood flow in the lumen: quasi-steady Stokes or Navier-Stokes, Taylor-Hood P2-P1.

At each measurement time the flow is steady (the default scene's Womersley
number is about 1.4; above 2 a warning says quasi-steady flow is a poor
model). Weak form, for all (v, q):

    int mu grad u : grad v + rho (u . grad u) . v - int p div v = - sum_ends int p_end n . v
    - int q div u = 0

Navier-Stokes is solved by Galerkin first; where Newton with continuation fails (the
straight lumen past Re ~950 on the default mesh), by SUPG/LSIC, whose residual-based terms
keep Poiseuille flow exact (:mod:`bayesart.physics.stabilized`; ``blood.stabilization``:
"auto", the default, "supg" always, "none" never). The solution says which it is.
No slip on the lumen surface; at the inlet and outlet the tangential velocity
is zero and the normal traction is the end pressure. With grad u : grad v
(not the symmetric gradient) these open ends are exact for developed flow,
and on a no-slip wall the boundary flux mu du/dn - p n equals the traction
sigma n, which is what :meth:`FlowModel.wall_force` hands to the solid.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
import scipy.sparse as sp
from skfem import (
    Basis,
    BilinearForm,
    ElementTetP1,
    ElementTetP2,
    ElementVector,
    FacetBasis,
    Functional,
    LinearForm,
    asm,
)
from skfem.helpers import ddot, div, dot, grad
from skfem.quadrature import get_quadrature

from ..linalg import solve_sparse
from ..mesh import RegionMesh, generate_mesh, region_mesh
from ..scene import Scene
from .checks import local_element_size
from .spaces import dof_components
from .stabilized import StabilizedFlow

__all__ = ["CELL_REYNOLDS_LIMIT", "FlowModel", "FlowResolutionWarning", "FlowSolution",
           "QuasiSteadyWarning", "WOMERSLEY_LIMIT"]

WOMERSLEY_LIMIT = 2.0


STALL_ITERATIONS = 6  # Newton steps without halving the best update before giving up


CELL_REYNOLDS_LIMIT = 50.0
"""Cell Reynolds number above which steady Navier-Stokes loses accuracy on the lumen mesh.

Measured on the straight default lumen (Poiseuille is exact there), Galerkin: flow-rate
error 3e-4 at cell Reynolds number 26, 1e-2 at 78, 6e-2 at 241 (element size 0.80 mm);
2e-5 at 13, 1.5e-4 at 39, 1.8e-3 at 129 (0.41 mm); no convergence at Re 1000 (cell
Reynolds number 320), where the SUPG/LSIC fallback converges (docs/stability.md). In the
stenosis at a 315 Pa drop (Re ~200, throat cell Reynolds number about 100) Galerkin's flow
rate is 0.24 % below a x0.6 mesh's, SUPG/LSIC's 2.9 % (9.5 % with PSPG)."""


class FlowResolutionWarning(UserWarning):
    """The steady Navier-Stokes flow is likely under-resolved (high cell Reynolds number)."""


class QuasiSteadyWarning(UserWarning):
    """The scene's Womersley number is too large for quasi-steady flow."""


@BilinearForm
def _viscous(u, v, w):
    return w["mu"] * ddot(grad(u), grad(v))


@BilinearForm
def _divergence(u, q, w):
    return -q * div(u)


@BilinearForm
def convection_jacobian(du, v, w):
    """Rho [(du . grad) u_k + (u_k . grad) du] . v."""
    uk = w["uk"]
    return w["rho"] * dot(np.einsum("ij...,j...->i...", uk.grad, du)
                          + np.einsum("ij...,j...->i...", grad(du), uk), v)


@LinearForm
def _convection(v, w):
    uk = w["uk"]
    return w["rho"] * dot(np.einsum("ij...,j...->i...", uk.grad, uk), v)


@LinearForm
def _stokes_momentum(v, w):
    """Mu grad u_k : grad v - p_k div v: the rows of A u_k + B^T p_k."""
    return w["mu"] * ddot(w["uk"].grad, grad(v)) - w["pk"] * div(v)


@LinearForm
def _continuity(q, w):
    """-q div u_k: the rows of B u_k."""
    g = w["uk"].grad
    return -q * (g[0, 0] + g[1, 1] + g[2, 2])


@LinearForm
def _divergence_of_test(v, w):
    """-div v: the rows of B^T 1."""
    return -div(v)


@LinearForm
def _end_pressure(v, w):
    return -dot(w.n, v)


@Functional
def _normal_flux(w):
    return dot(w["u"], w.n)


@dataclass(frozen=True)
class FlowSolution:
    """A steady flow: velocity dofs (m/s) and pressure dofs (Pa) of a :class:`FlowModel`."""

    velocity: np.ndarray
    pressure: np.ndarray
    inlet_pressure: float
    outlet_pressure: float
    iterations: int = 0
    stabilized: bool = False  # solved with the SUPG/LSIC terms (Navier-Stokes only)


@dataclass
class FlowModel:
    """The discrete lumen flow of a scene (reference configuration).

    Build with :meth:`from_scene`. Velocity dof ``3 n + a`` is component ``a``
    at P2 node ``n``.
    """

    scene: Scene
    region: RegionMesh
    quadrature_order: int = 4
    u: Basis = field(init=False)
    p: Basis = field(init=False)

    @classmethod
    def from_scene(cls, scene: Scene, region: RegionMesh | None = None) -> FlowModel:
        """Mesh (or reuse ``region``) the lumen of ``scene`` and set up its flow."""
        if scene.womersley_number > WOMERSLEY_LIMIT:
            warnings.warn(
                f"Womersley number {scene.womersley_number:.2f} > {WOMERSLEY_LIMIT}: inertia "
                "of the pulsatile flow matters and quasi-steady flow is a poor model",
                QuasiSteadyWarning, stacklevel=2)
        if region is None:
            region = region_mesh(generate_mesh(scene), ("blood",))
        return cls(scene, region)

    def __post_init__(self) -> None:
        mesh = self.region.mesh
        quadrature = get_quadrature(mesh.elem.refdom, self.quadrature_order)
        self.u = Basis(mesh, ElementVector(ElementTetP2()), quadrature=quadrature)
        self.p = Basis(mesh, ElementTetP1(), quadrature=quadrature, mapping=self.u.mapping)
        blood = self.scene.config.blood
        self.viscosity, self.density = blood.viscosity, blood.density
        nu = self.u.N
        comp = dof_components(self.u)
        self.component = comp
        self.wall_dofs = self.u.get_dofs(mesh.boundaries["lumen_surface"]).flatten()
        ends = np.concatenate([self.u.get_dofs(mesh.boundaries[n]).flatten()
                               for n in ("inlet", "outlet")])
        tangential = ends[comp[ends] < 2]
        self.fixed = np.union1d(self.wall_dofs, tangential)
        self.free = np.setdiff1d(np.arange(nu), self.fixed)

    # the matrices are assembled on first use: a model on a moved lumen that only
    # evaluates residuals (:meth:`stokes_residual`) never needs them
    @cached_property
    def A(self) -> sp.csr_matrix:
        """The viscous block, mu grad u : grad v (velocity dofs)."""
        return asm(_viscous, self.u, mu=self.viscosity).tocsr()

    @cached_property
    def B(self) -> sp.csr_matrix:
        """The divergence block, -q div u (pressure rows, velocity columns)."""
        return asm(_divergence, self.u, self.p).tocsr()

    @cached_property
    def end_load(self) -> dict[str, np.ndarray]:
        """The load of a unit pressure on the inlet and on the outlet, -int n . v."""
        mesh = self.region.mesh
        return {name: asm(_end_pressure, FacetBasis(mesh, self.u.elem,
                                                     facets=mesh.boundaries[name],
                                                     intorder=self.quadrature_order))
                for name in ("inlet", "outlet")}

    def stokes_residual(self, velocity: np.ndarray, pressure: np.ndarray, p_in: float,
                        p_out: float) -> tuple[np.ndarray, np.ndarray]:
        """The Stokes residual of a flow, by linear forms (no matrix is assembled).

        Parameters
        ----------
        velocity, pressure : ndarray
            Dofs; the pressure in the gauge p - p_out, as the solvers use it.
        p_in, p_out : float
            End pressures, Pa.

        Returns
        -------
        residual : ndarray, (n_velocity_dofs + n_pressure_dofs,)
            [A u + B^T p - (p_in - p_out) e_in; B u].
        push : ndarray, (n_velocity_dofs,)
            B^T 1 - e_in - e_out: the momentum residual of a uniform unit pressure (zero
            but at the wall dofs, where it is the pressure's push on the wall).
        """
        uk = self.u.interpolate(velocity)
        pk = self.p.interpolate(pressure)
        momentum = asm(_stokes_momentum, self.u, uk=uk, pk=pk, mu=self.viscosity)
        continuity = asm(_continuity, self.p, uk=uk)
        e_in, e_out = self.end_load["inlet"], self.end_load["outlet"]
        push = asm(_divergence_of_test, self.u) - e_in - e_out
        return np.concatenate([momentum - (p_in - p_out) * e_in, continuity]), push

    @cached_property
    def stabilization(self) -> StabilizedFlow:
        """The SUPG/LSIC terms of steady Navier-Stokes (used as ``blood.stabilization`` says).

        Stokes flow is never stabilized (Taylor-Hood is stable, and nothing is convected).
        """
        return StabilizedFlow(self.u, self.p, self.viscosity, self.density)

    def linearized(self, velocity: np.ndarray | None, stabilized: bool = False
                   ) -> sp.csr_matrix:
        """The saddle-point matrix of the flow linearized about ``velocity`` (None: Stokes).

        [[A + C, B^T], [B, 0]] with C the convection Jacobian, plus with ``stabilized`` the
        stabilization's momentum blocks (their parameters frozen at ``velocity``: see
        :mod:`bayesart.physics.stabilized`). All dofs, fixed ones included.
        """
        if velocity is None:
            return sp.bmat([[self.A, self.B.T], [self.B, None]], format="csr")
        J = self.A + asm(convection_jacobian, self.u, uk=self.u.interpolate(velocity),
                         rho=self.density)
        blocks = [[J, self.B.T], [self.B, None]]
        if stabilized:
            uu, up = self.stabilization.jacobian(velocity)
            blocks = [[J + uu, self.B.T + up], [self.B, None]]
        return sp.bmat(blocks, format="csr")

    def momentum_residual(self, velocity: np.ndarray, pressure: np.ndarray,
                          load: np.ndarray, stabilized: bool = False
                          ) -> tuple[np.ndarray, np.ndarray]:
        """The steady Navier-Stokes residual (momentum, continuity) with the given end load.

        With ``stabilized`` the SUPG/LSIC terms are added to the momentum rows.
        """
        r_u = self.A @ velocity + self.B.T @ pressure - load + asm(
            _convection, self.u, uk=self.u.interpolate(velocity), rho=self.density)
        r_p = self.B @ velocity
        if stabilized:
            r_u = r_u + self.stabilization.residual(velocity, pressure)
        return r_u, r_p

    @property
    def n_unknowns(self) -> int:
        """Velocity plus pressure dofs."""
        return self.u.N + self.p.N

    def _load(self, p_in: float, p_out: float) -> np.ndarray:
        """The end-pressure load in the gauge p - p_out.

        A uniform pressure drives no flow (B^T 1 equals the two end loads to
        roundoff), so the solvers work with the pressure less p_out and add it back:
        a tiny drop under a large uniform pressure would otherwise put the
        velocity below the roundoff of the pressure's load.
        """
        return (p_in - p_out) * self.end_load["inlet"]

    def _solve_linear(self, K: sp.spmatrix, rhs_u: np.ndarray, rhs_p: np.ndarray,
                      wall_values: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Solve the saddle point K with the fixed velocity dofs set (zero or ``wall_values``)."""
        nu, free = self.u.N, self.free
        x_fixed = np.zeros(nu)
        if wall_values is not None:
            x_fixed[self.fixed] = wall_values[self.fixed]
        rhs = np.concatenate([rhs_u, rhs_p]) - K @ np.concatenate([x_fixed, np.zeros(self.p.N)])
        keep = np.concatenate([free, nu + np.arange(self.p.N)])
        x = solve_sparse(K[keep][:, keep], rhs[keep])
        u = x_fixed.copy()
        u[free] = x[:len(free)]
        return u, x[len(free):]

    def solve_stokes(self, p_in: float, p_out: float) -> FlowSolution:
        """Stokes flow driven by the end pressures p_in, p_out (Pa)."""
        u, p = self._solve_linear(self.linearized(None), self._load(p_in, p_out),
                                  np.zeros(self.p.N))
        return FlowSolution(u, p + p_out, p_in, p_out)

    def _newton(self, p_in: float, p_out: float, u: np.ndarray, p: np.ndarray, tol: float,
                max_iterations: int, stabilized: bool
                ) -> tuple[np.ndarray, np.ndarray, int, float]:
        """Newton for the steady Navier-Stokes equations from (u, p).

        Returns (u, p, iterations, last relative update); the update is above ``tol``
        when Newton diverged or stalled (six steps without halving the best update:
        no steady solution nearby, not slow convergence).
        """
        load = self._load(p_in, p_out)
        p = p - p_out  # the gauge of _load
        update, best, stalled = np.inf, np.inf, 0
        it = 0
        for it in range(1, max_iterations + 1):  # noqa: B007 (returned)
            residual_u, residual_p = self.momentum_residual(u, p, load, stabilized)
            du, dp = self._solve_linear(self.linearized(u, stabilized), -residual_u, -residual_p)
            u_new, p_new = u + du, p + dp
            update = np.linalg.norm(du) / max(np.linalg.norm(u_new), 1e-300)
            if not np.isfinite(update):
                break
            u, p = u_new, p_new
            if update <= tol:
                break
            best, stalled = (update, 0) if update < 0.5 * best else (best, stalled + 1)
            if stalled >= STALL_ITERATIONS:
                break
        return u, p + p_out, it, update

    def solve_navier_stokes(self, p_in: float, p_out: float, tol: float = 1e-10,
                            max_iterations: int = 30, max_steps: int = 40,
                            max_total: int = 200) -> FlowSolution:
        """Steady Navier-Stokes by Newton's method, with continuation in the pressure drop.

        Newton starts from the Stokes flow. When it does not converge, the drop
        p_in - p_out is raised in steps from zero (the uniform part of the end
        pressures drives no flow), each step's Newton starting from the last
        converged flow; a failed step is halved, a converged one lengthened. With
        ``blood.stabilization = "auto"`` (the default) this is done for Galerkin first
        and, only where it fails, for the SUPG/LSIC-stabilized equations; ``"supg"``
        solves the stabilized ones alone, ``"none"`` Galerkin alone. The solution's
        ``stabilized`` says which it is.

        Raises
        ------
        RuntimeError
            When continuation does not reach the drop: a step halved below 1/64 of the
            drop, ``max_steps`` steps or ``max_total`` Newton iterations in all; the message
            gives the Reynolds number and the last update.
        """
        mode = self.scene.config.blood.stabilization
        tries = {"auto": (False, True), "supg": (True,), "none": (False,)}[mode]
        total = 0
        for stabilized in tries:
            # before a fallback Galerkin gets a third of the iterations: where it converges
            # it takes a few (8 in the stenosis at 315 Pa), where it stalls it would spend
            # them all before the stabilized solve starts
            budget = max_total // 3 if len(tries) > 1 and not stabilized else max_total
            u, p, it, update = self._continuation(p_in, p_out, tol, max_iterations, max_steps,
                                                  budget, stabilized)
            total += it
            if update <= tol:
                sol = FlowSolution(u, p, p_in, p_out, iterations=total, stabilized=stabilized)
                self.check_resolution(sol, stacklevel=3)
                return sol
        sol = self.solve_stokes(p_in, p_out)
        raise RuntimeError(
            f"steady Navier-Stokes did not converge in {total} Newton iterations "
            f"(Reynolds number {self.reynolds_number(sol):.0f} of the Stokes flow, last "
            f"relative update {update:.2e}), continuation in the pressure drop included"
            + (", Galerkin and stabilized" if len(tries) > 1 else "") + "; lower "
            "`load.axial_pressure_drop` or use `blood.model = 'stokes'`")

    def _continuation(self, p_in: float, p_out: float, tol: float, max_iterations: int,
                      max_steps: int, max_total: int, stabilized: bool
                      ) -> tuple[np.ndarray, np.ndarray, int, float]:
        """Newton from the Stokes flow, then continuation in the drop where it fails."""
        sol = self.solve_stokes(p_in, p_out)
        u, p, it, update = self._newton(p_in, p_out, sol.velocity, sol.pressure, tol,
                                        max_iterations, stabilized)
        total = it
        if not update <= tol and max_iterations > 1:  # continuation in the drop
            drop = p_in - p_out
            s, ds, steps = 0.0, 0.25, 0
            while s < 1.0 and steps < max_steps and ds >= 1 / 64 and total < max_total:
                steps += 1
                t = min(1.0, s + ds)
                if s == 0.0:  # from the Stokes flow of this drop
                    start = self.solve_stokes(p_out + t * drop, p_out)
                    u0, p0 = start.velocity, start.pressure
                else:  # extrapolate the last converged flow to the new drop
                    u0, p0 = u * (t / s), p_out + (p - p_out) * (t / s)
                un, pn, it, update = self._newton(p_out + t * drop, p_out, u0, p0, tol,
                                                  max_iterations, stabilized)
                total += it
                if update <= tol:
                    s, u, p = t, un, pn
                    ds = min(2 * ds, 1.0)
                else:
                    ds /= 2
            if s < 1.0 and update <= tol:  # the last step converged, the drop not reached
                update = np.inf
        return u, p, total, update

    def solve(self, p_in: float, p_out: float) -> FlowSolution:
        """The scene's flow model (``blood.model``) at the given end pressures."""
        if self.scene.config.blood.model == "navier-stokes":
            return self.solve_navier_stokes(p_in, p_out)
        return self.solve_stokes(p_in, p_out)

    # --- outputs -------------------------------------------------------------------
    def flow_rate(self, sol: FlowSolution, surface: str = "outlet") -> float:
        """Volume flow rate through an end, m^3/s (positive out of the lumen)."""
        mesh = self.region.mesh
        fb = FacetBasis(mesh, self.u.elem, facets=mesh.boundaries[surface],
                        intorder=self.quadrature_order)
        return float(_normal_flux.assemble(fb, u=fb.interpolate(sol.velocity)))

    def nodal_velocity(self, velocity: np.ndarray) -> np.ndarray:
        """Velocity at the P2 nodes, shape (3, n_nodes)."""
        return velocity.reshape(-1, 3).T

    def node_locations(self) -> np.ndarray:
        """Coordinates of the P2 nodes, shape (3, n_nodes)."""
        return self.u.doflocs[:, ::3]

    def nodal_gradient(self, velocity: np.ndarray, nodes: np.ndarray) -> np.ndarray:
        """Velocity gradient at P2 nodes, averaged over the elements that share them.

        Returns an array of shape (len(nodes), 3, 3) with entry [n, i, j] = d u_i / d x_j.
        """
        mesh = self.region.mesh
        X = ElementTetP2.doflocs.T  # reference node positions, in the local dof order
        at_nodes = Basis(mesh, self.u.elem, quadrature=(X, np.ones(X.shape[1])),
                         mapping=self.u.mapping)
        g = at_nodes.interpolate(velocity).grad  # (3, 3, E, 10)
        local_nodes = self.u.element_dofs[0::3] // 3  # (10, E)
        want = np.full(self.u.N // 3, -1)
        want[nodes] = np.arange(len(nodes))
        slot = want[local_nodes].T  # (E, 10)
        keep = slot >= 0
        total = np.zeros((len(nodes), 3, 3))
        count = np.zeros(len(nodes))
        vals = np.transpose(g, (2, 3, 0, 1))[keep]  # (k, 3, 3)
        np.add.at(total, slot[keep], vals)
        np.add.at(count, slot[keep], 1.0)
        return total / count[:, None, None]

    def cell_reynolds_number(self, sol: FlowSolution) -> float:
        """The cell Reynolds number rho max|u| h / (2 mu), h the lumen's median longest edge."""
        mesh = self.region.mesh
        h = local_element_size(mesh.p, mesh.t, mesh.p.mean(axis=1), np.inf)
        speed = float(np.max(np.linalg.norm(self.nodal_velocity(sol.velocity), axis=0)))
        return self.density * speed * h / (2.0 * self.viscosity)

    def check_resolution(self, sol: FlowSolution, stacklevel: int = 2) -> float:
        """The cell Reynolds number; warns when it exceeds :data:`CELL_REYNOLDS_LIMIT`.

        The warning is a :class:`FlowResolutionWarning`.
        """
        re_h = self.cell_reynolds_number(sol)
        if re_h > CELL_REYNOLDS_LIMIT:
            warnings.warn(
                f"cell Reynolds number {re_h:.0f} > {CELL_REYNOLDS_LIMIT:g}: the steady "
                "Navier-Stokes flow is likely under-resolved on this lumen mesh (in the straight "
                "default lumen Galerkin's flow rate is off Poiseuille by 1 % at 78 and 6 % at "
                "241); raise `mesh.wall_layers` (the lumen's element size is the wall "
                "thickness over it)",
                FlowResolutionWarning, stacklevel=stacklevel + 1)
        return re_h

    def reynolds_number(self, sol: FlowSolution) -> float:
        """Re = rho U D / mu with U the mean velocity through the outlet."""
        R = self.scene.length("lumen_radius")
        U = abs(self.flow_rate(sol)) / (np.pi * R**2)
        return self.density * U * 2 * R / self.viscosity

    def wall_force(self, sol: FlowSolution) -> np.ndarray:
        """Nodal force of the blood on the wall, at the lumen-surface velocity dofs (N).

        The variationally consistent reaction: the residual of the flow
        equations tested with the wall's basis functions is the force the wall
        exerts on the blood; the blood pushes back with its negative.
        """
        load = sol.inlet_pressure * self.end_load["inlet"] \
            + sol.outlet_pressure * self.end_load["outlet"]
        if self.scene.config.blood.model == "navier-stokes":
            r = self.momentum_residual(sol.velocity, sol.pressure, load, sol.stabilized)[0]
        else:
            r = self.A @ sol.velocity + self.B.T @ sol.pressure - load
        force = np.zeros(self.u.N)
        force[self.wall_dofs] = -r[self.wall_dofs]
        return force
