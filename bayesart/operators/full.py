r"""The full-order forward operator: reduced (linearized) FSI on the reference configuration.

See docs/model.md §2. For the wall-stiffness parameters theta:

1. base flow (v0, p0)(t_j) on the reference lumen: independent of theta,
   computed once at set-up;
2. solid: (A(theta) + D_j) u_j = f_j, f_j the force of the base flow on the
   wall and D_j its change as the wall moves (the pressure acts on the moved
   surface: a first-order effect, |delta|/R, that a dead load would miss);
3. flow perturbation v1_j: the linearized flow (Stokes, or Oseen about v0)
   with the transpiration condition v1 = d(delta)/dt - (delta . grad) v0 on the
   wall, delta = u_j there; v1 is linear in delta;
4. predictions: u at the displacement points, v0 + v1 at the velocity points.

The gap to a fully coupled solution is O(|delta|^2 / R^2). Only what the scene
observes is built: with no velocity points no flow is solved at all, and the
wall is loaded by the lumen pressure p(t) - drop(t)/2 (the mean of the inlet
and outlet pressures).
"""

from __future__ import annotations

import time
from collections.abc import Sequence

import numpy as np
import scipy.sparse as sp

from ..linalg import Factorized
from ..measure import gradient_observation_matrix, locate_points, observation_matrix
from ..measure.measurements import Measurements
from ..measure.points import displacement_points, velocity_points
from ..mesh import generate_mesh, region_mesh, solid_volumes
from ..physics.checks import check_small_strain
from ..physics.coupling import LumenInterface
from ..physics.flow import FlowModel, FlowSolution
from ..physics.moving import MovingLumen
from ..physics.solid import SolidModel
from ..physics.waveform import read_pressure_trace, waveform
from ..scene import Scene
from .base_flow import BaseFlow, base_flow, eulerian_change
from .protocol import DEFAULT_PARAMETERS, PARAMETERS, parse_theta
from .solid_solver import SOLVERS, SolidSolver

__all__ = ["PARAMETERS", "SOLVERS", "BaseFlow", "FullOrderOperator", "SolidSolver",
           "eulerian_change"]

FLOW_PERTURBATIONS = ("transpiration", "mesh-derivative")


def _waveform(scene: Scene, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """w(t) and dw/dt (:mod:`bayesart.physics.waveform`: the cosine or a measured trace)."""
    return waveform(scene, t), waveform(scene, t, 1)


def waveform_second_derivative(scene: Scene, t: np.ndarray) -> np.ndarray:
    """d^2 w / dt^2 of the waveform of :func:`_waveform`."""
    return waveform(scene, t, 2)


class FullOrderOperator:
    """Predicted measurements for given wall-stiffness parameters, by the full-order model.

    Parameters
    ----------
    scene : Scene
    parameters : sequence of str
        The free parameters, in the order of an array ``theta``: any of
        :data:`~bayesart.scene.parameters.PARAMETERS` (the spot's ``G_s``, ``alpha``,
        centre ``z0``, ``phi0``, ``r0`` and the healthy wall's ``G_0``), in the scene
        file's units; ``("G_s", "alpha")`` by default. The mesh stays the scene's
        whatever the centre: a moving spot needs a mesh refined wherever it may go.
    flow_perturbation : {"mesh-derivative", "transpiration"}, optional
        How the wall motion enters the flow and the wall force.
        ``"mesh-derivative"`` (the default for Stokes flow) differentiates the
        discrete flow with respect to the lumen's mesh as it moves with the wall
        (exact, from the reference lumen's factorization): consistent with the
        partitioned FSI at the discrete level, so their gap is second order in the load.
        ``"transpiration"`` (the default for Navier-Stokes) solves the
        linearized flow on the reference lumen with v1 = d(delta)/dt -
        (delta . grad) v0 on the wall, and the pressure's load stiffness on
        the wall: three times cheaper, first order in the load up to a
        discretization mismatch of O(h^2 |delta|).
    solver : {"direct", "krylov"}, optional
        How the solid system A(theta) is solved at each :meth:`predict`.
        ``"direct"`` factorizes it (symmetric indefinite PARDISO); ``"krylov"``
        runs GMRES preconditioned by one factorization of the homogeneous wall's
        system (:meth:`reference_factorization`, made on first use and kept), to a
        relative residual of :data:`~bayesart.operators.solid_solver.KRYLOV_RTOL`. The
        two agree to better than 1e-8 (5.5e-12 measured on the default scene);
        :attr:`last_solve` says what the last prediction's solves cost.

    Notes
    -----
    Set-up (meshes, base flow, factorized flow perturbation, observation
    matrices) happens once; each :meth:`predict` refills the solid system and
    solves it (Stokes: three solves, one for the unit load and two for the moved
    wall's corrections), and reads the flow's change on the moved lumen from the
    reference lumen's factorization.
    """

    def __init__(self, scene: Scene, parameters: Sequence[str] = DEFAULT_PARAMETERS,
                 flow_perturbation: str | None = None, solver: str = "direct"):
        self.solver = solver
        self._reference: Factorized | None = None
        self._factorization: Factorized | None = None
        self.last_solve: dict = {}
        stokes = scene.config.blood.model == "stokes"
        if flow_perturbation is None:
            flow_perturbation = "mesh-derivative" if stokes else "transpiration"
        if flow_perturbation not in FLOW_PERTURBATIONS:
            raise ValueError(f"`flow_perturbation` must be one of {FLOW_PERTURBATIONS}, "
                             f"but got {flow_perturbation!r}")
        if flow_perturbation == "mesh-derivative" and not stokes:
            raise ValueError("`flow_perturbation` = 'mesh-derivative' is built for "
                             "`blood.model` = 'stokes'; use 'transpiration' for Navier-Stokes")
        self.flow_perturbation = flow_perturbation
        unknown = [p for p in parameters if p not in PARAMETERS]
        if unknown or len(set(parameters)) != len(parameters) or not parameters:
            raise ValueError(f"`parameters` must be distinct names from {PARAMETERS}, "
                             f"but got {tuple(parameters)}")
        start = time.perf_counter()
        if scene.config.load.pressure_file is not None:  # checked before any numerics
            read_pressure_trace(scene.config.load.pressure_file,
                                scene.config.load.period)
        self.scene = scene
        self.parameters = tuple(parameters)
        self.times = scene.times
        m = scene.config.measurements
        observes_velocity = m.velocity_points_file is not None or m.velocity_points > 0
        self.displacement_points = displacement_points(scene)
        self.velocity_points = velocity_points(scene) if observes_velocity else np.zeros((0, 3))
        self.n_velocity = len(self.velocity_points)
        self.n_displacement = len(self.displacement_points)
        raw = generate_mesh(scene)
        self.solid = SolidModel.from_scene(scene, region=region_mesh(raw,
                                                                     solid_volumes(scene, raw)))
        self.C_u = observation_matrix(self.solid.spaces.u, self.displacement_points,
                                      what="displacement point")
        self.resolution = self.solid.resolution(stacklevel=3)
        self._strain_checked = False
        self.flow = None
        w, dw = _waveform(scene, self.times)
        ld = scene.config.load
        amp, drop = ld.pressure_amplitude, ld.axial_pressure_drop
        self._w, self._dw = w, dw
        self._base: BaseFlow | None = None
        if self.n_velocity == 0:
            self._loads = np.outer(self.solid.unit_load[self.solid.free], (amp - drop / 2) * w)
            self._load_rates = np.outer(self.solid.unit_load[self.solid.free], (amp - drop / 2) * dw)
            unit = self.solid.load_stiffness(1.0)
            self._load_stiffness = [(amp - drop / 2) * wj * unit for wj in w]
        else:
            self.flow = FlowModel.from_scene(scene, region=region_mesh(raw, ("blood",)))
            self.interface = LumenInterface(self.flow, self.solid)
            self._velocity_cells = locate_points(self.flow.u.mesh, self.flow.u.mapping,
                                                 self.velocity_points, "velocity point")
            self.C_v = observation_matrix(self.flow.u, self.velocity_points,
                                          located=self._velocity_cells)
            (self._loads, self._load_rates, self._load_stiffness, self._base,
             self.wall_nodes) = base_flow(self.scene, self.flow, self.solid, self.interface)
        self.setup_time_s = time.perf_counter() - start

    @property
    def solver(self) -> str:
        """How the solid is solved, ``"direct"`` or ``"krylov"`` (settable)."""
        return self._solver

    @solver.setter
    def solver(self, value: str) -> None:
        if value not in SOLVERS:
            raise ValueError(f"`solver` must be one of {SOLVERS}, but got {value!r}")
        self._solver = value

    # --- evaluation ----------------------------------------------------------------
    # --- the structure the offline stage builds on ------------------------------
    @property
    def waveform(self) -> tuple[np.ndarray, np.ndarray]:
        """The load's time factor w(t_j) and its rate dw/dt(t_j) at the times."""
        return self._w, self._dw

    @property
    def loads(self) -> np.ndarray:
        """The solid's load at each time, free dofs (n_free, p), N."""
        return self._loads

    @property
    def load_stiffness(self) -> list:
        """The change of the wall load as the wall moves, one matrix per time (free dofs)."""
        return self._load_stiffness

    @property
    def base_flow(self) -> BaseFlow | None:
        """The base flow on the reference lumen (None when no velocity is observed)."""
        return self._base

    def end_pressures(self, j: int) -> tuple[float, float, float, float]:
        """Inlet and outlet pressure (Pa) at time index ``j``, and w(t_j), dw/dt(t_j)."""
        ld = self.scene.config.load
        w = self._w[j]
        amp, drop = ld.pressure_amplitude, ld.axial_pressure_drop
        return amp * w, (amp - drop) * w, w, self._dw[j]

    def _theta(self, theta) -> dict[str, float]:
        return parse_theta(theta, self.parameters, self.scene.parameter_values)

    def shear_modulus(self, theta) -> np.ndarray:
        """G at the solid's quadrature points for ``theta``."""
        p = self._theta(theta)
        return self.solid.shear_modulus(p)

    def reference_factorization(self) -> Factorized:
        """The solid system of the homogeneous wall (G_0), factorized once per operator.

        The Krylov solver's preconditioner: every A(theta) differs from it only by the
        stiffening, (G_s - G_0) exp(-alpha |x - x0|^2) in the wall.
        """
        if self._reference is None:
            G_0 = self.scene.config.wall.shear_modulus.G_0
            self._reference = Factorized(self.solid.system(self.solid.shear_modulus({"G_s": G_0})),
                                         symmetric=True)
        return self._reference

    def solid_solver(self, theta) -> SolidSolver:
        """The solid system A(theta), ready to solve (``self.solver``: direct or Krylov).

        Direct: the operator keeps one factorization and refills it for each theta
        (:meth:`~bayesart.linalg.Factorized.refactorize`: the pattern's analysis is
        made once). Krylov: GMRES preconditioned by :meth:`reference_factorization`.
        """
        A = self.solid.system(self.shear_modulus(theta))
        nf = self.solid.sizes[0]
        if self.solver == "krylov":
            return SolidSolver(A, nf, preconditioner=self.reference_factorization())
        start = time.perf_counter()
        if self._factorization is None:
            self._factorization = Factorized(A, symmetric=True)
        else:
            self._factorization.refactorize(A)
        return SolidSolver(A, nf, factorization=self._factorization,
                           factorization_s=time.perf_counter() - start)

    def _dofs(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Free-dof solutions (n_free, 2p) as all dofs: the p states and their p rates."""
        p = len(self.times)
        u = np.zeros((self.solid.spaces.n_displacement, x.shape[1]))
        u[self.solid.free] = x
        return u[:, :p], u[:, p:]

    def solve_displacement(self, theta) -> tuple[np.ndarray, np.ndarray]:
        """Solid displacement dofs at each time and their time derivatives, (n_dofs, p) each."""
        solve = self.solid_solver(theta)
        p = len(self.times)
        x = solve(np.hstack([self._loads, self._load_rates]))
        # the blood's pressure acts on the moved wall: (K + D_j) u_j = f_j, to first order
        # in D (|D u| / |f| ~ |delta| / R) with one more solve on the same system
        ratio = np.divide(self._dw, self._w)
        corr = np.zeros_like(x)
        for j, D in enumerate(self._load_stiffness):
            Du = D @ x[:, j]
            corr[:, j] = -Du
            corr[:, p + j] = -(ratio[j] * Du + D @ x[:, p + j])
        u, du = self._dofs(x + solve(corr))
        self.last_solve = solve.report()
        if not self._strain_checked:  # once per operator: the strain scales with the load
            self._strain_checked = True
            check_small_strain(self.solid.max_strain(u), stacklevel=3)
        return u, du

    def perturbation(self, j: int, delta: np.ndarray, delta_rate: np.ndarray) -> np.ndarray:
        """Flow perturbation v1 at time index j for a wall displacement (flow dofs)."""
        return self.perturbation_solution(j, delta, delta_rate)[0]

    def perturbation_solution(self, j: int, delta: np.ndarray, delta_rate: np.ndarray
                              ) -> tuple[np.ndarray, np.ndarray]:
        """Velocity (flow dofs) and pressure of the flow perturbation at time index j."""
        flow = self.flow
        g = np.zeros(flow.u.N)
        nodes = self.wall_nodes
        d = self.interface.to_flow(delta).reshape(-1, 3)[nodes]
        dd = self.interface.to_flow(delta_rate).reshape(-1, 3)[nodes]
        grad_v0 = self._base.wall_gradient[j]
        g_nodes = dd - np.einsum("nij,nj->ni", grad_v0, d)
        for a in range(3):
            g[3 * nodes + a] = g_nodes[:, a]
        lu, lift, keep = self._base.solvers[j]
        x = lu.solve(-(lift @ g[flow.fixed]))
        v1 = g.copy()
        v1[flow.free] = x[:len(flow.free)]
        return v1, x[len(flow.free):]

    def moving_lumen(self):
        """The lumen that follows the wall (built on first use)."""
        if getattr(self, "_moving", None) is None:
            self._moving = MovingLumen(self.flow)
        return self._moving

    @property
    def velocity_gradient_matrix(self) -> sp.csr_matrix:
        """Gradient of a flow field at the velocity points (rows ``9 i + 3 a + b``), built once."""
        if getattr(self, "_G_v", None) is None:
            self._G_v = gradient_observation_matrix(self.flow.u, self.velocity_points,
                                                    located=self._velocity_cells)
        return self._G_v

    def mesh_derivative(self, d: np.ndarray, p_in: float, p_out: float, base: np.ndarray
                        ) -> tuple[np.ndarray, np.ndarray]:
        """Change of the velocity at the (fixed) points and of the wall force, wall moved by d.

        The derivative of the discrete Stokes flow with respect to the lumen's
        mesh, moved by the harmonic extension of ``d`` (:meth:`mesh_derivative_fields`).
        The velocity at a fixed point x is v_h(x) = sum_i v_i(h) phi_i(xi_h(x)):
        its derivative is C dv/dh - grad v0(x) . m(x), with m the mesh
        displacement and xi the reference coordinates in the element that
        holds x on the reference lumen. Unlike a difference of samples taken
        on each moved mesh, this is linear in d even for a point that an
        element face crosses as the mesh moves, so the sum of the responses to
        basis modes is the response to their sum.

        Parameters
        ----------
        d : ndarray
            Wall displacement (flow dofs, wall only).
        p_in, p_out : float
            End pressures, Pa.
        base : ndarray
            The flow (velocity dofs) on the reference lumen at these pressures.

        Returns
        -------
        velocity : ndarray, shape (n_velocity, 3)
        force : ndarray
            On the solid's free dofs.
        """
        dv, motion, force = self.mesh_derivative_fields(d, p_in, p_out)
        return eulerian_change(self.C_v, self.velocity_gradient_matrix, dv, motion, base), force

    def mesh_derivative_fields(self, d: np.ndarray, p_in: float, p_out: float
                               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The fields of :meth:`mesh_derivative`, before they are read at the points.

        The flow x(h) on the lumen moved by h m solves K(h) x = F(h) (no slip on the
        wall); its derivative solves K(0) dx = -dr, with dr the derivative of the
        residual K(h) x(0) - F(h) at fixed dofs, assembled exactly on the reference lumen
        (:meth:`~bayesart.physics.moving.MovingLumen.residual_derivative`), and one solve
        on the reference lumen's factorization (no moved mesh is built or factorized).

        Returns
        -------
        dv : ndarray
            d(velocity dofs)/dh on the moved lumen (flow dofs).
        motion : ndarray
            The mesh displacement m, the wall's ``d`` extended into the lumen (flow dofs).
        force : ndarray
            The change of the wall force (solid free dofs).
        """
        flow, lumen = self.flow, self.moving_lumen()
        lu, _, keep = self._base.solvers[0]  # Stokes: the reference saddle point, shared
        nu, n_free = flow.u.N, len(flow.free)
        # the reference flow at these pressures, in the gauge p - p_out
        x0 = lu.solve(np.concatenate([flow._load(p_in, p_out), np.zeros(flow.p.N)])[keep])
        u0 = np.zeros(nu)
        u0[flow.free] = x0[:n_free]
        gauge, uniform = lumen.residual_derivative(d, u0, x0[n_free:], p_in, p_out)
        dx = lu.solve(-gauge[keep])
        dv = np.zeros(nu)
        dv[flow.free] = dx[:n_free]
        # the wall force is minus the momentum residual at the wall dofs, with the full
        # pressure (a uniform pressure pushes on the wall): its derivative adds K(0) dx
        momentum = gauge[:nu] + p_out * uniform + flow.A @ dv + flow.B.T @ dx[n_free:]
        force = np.zeros(nu)
        force[flow.wall_dofs] = -momentum[flow.wall_dofs]
        return dv, lumen.extend(d), self.interface.to_solid(force)[self.solid.free]

    def wall_velocity_force(self, rate: np.ndarray) -> np.ndarray:
        """Force (solid free dofs) of the Stokes flow driven by the wall velocity ``rate``.

        The viscous traction of the transpiration v1 = rate on the reference lumen;
        linear in ``rate`` and independent of the end pressures (Stokes).
        """
        v, p = self.perturbation_solution(0, np.zeros_like(rate), rate)
        return self.interface.to_solid(self.flow.wall_force(FlowSolution(v, p, 0.0, 0.0))
                                       )[self.solid.free]

    def _predict_mesh_derivative(self, theta) -> Measurements:
        """Prediction with the discrete moved-lumen derivative for both flow and wall force.

        Stokes: every load is w(t) times one, so the unit-load solution a gives
        u0_j = w_j a and its rate dw_j a. The wall moved by u0_j at the pressure w_j
        changes the force by w_j^2 S(a) (S the mesh derivative at unit pressure), and
        the wall's velocity adds the viscous force dw_j V(a). The first-order
        correction of the displacement is therefore w^2 s + dw q and its rate
        2 w dw s + d2w q, with s = A^-1 S(a) and q = A^-1 V(a): three solves of the
        solid and one mesh derivative whatever the number of times.
        """
        solve = self.solid_solver(theta)
        p = len(self.times)
        w, dw = self._w, self._dw
        d2w = waveform_second_derivative(self.scene, self.times)
        full = np.zeros((self.solid.spaces.n_displacement, 3))
        full[self.solid.free, 0] = solve((self._loads[:, 0] / w[0])[:, None])[:, 0]
        a = full[:, 0]
        # Stokes: the flow of the wall velocity is linear and pressure-free, so the unit-load
        # state a gives it for every time as dw_j times one response
        viscous = self.wall_velocity_force(a)
        rate_velocity = (self.C_v @ self.perturbation(0, np.zeros_like(a), a)).reshape(-1, 3)
        p_in, p_out, _, _ = self.end_pressures(0)
        p_in, p_out = p_in / w[0], p_out / w[0]  # the unit pressures
        base = self._base.velocity[0] / w[0]
        d = self.moving_lumen().wall_only(self.interface.to_flow(a))
        dv, df = self.mesh_derivative(d, p_in, p_out, base)
        full[self.solid.free, 1:] = solve(np.column_stack([df, viscous]))
        s, q = full[:, 1], full[:, 2]
        rest = np.outer(s, w**2) + np.outer(q, dw)
        rest_rate = np.outer(s, 2 * w * dw) + np.outer(q, d2w)
        u = np.outer(a, w) + rest
        self.last_solve = solve.report()
        vel = np.zeros((self.n_velocity, 3, p))
        v0 = (self.C_v @ base).reshape(-1, 3)
        for j in range(p):
            # the base flow, its change on the moved lumen, and the flow of the wall velocity;
            # the velocity's derivative was taken about w a, the small rest (|delta| / R of
            # it) enters through the transpiration perturbation
            vel[:, :, j] = (w[j] * v0 + w[j] ** 2 * dv + dw[j] * rate_velocity
                            + (self.C_v @ self.perturbation(j, rest[:, j], rest_rate[:, j])
                               ).reshape(-1, 3))
        disp = (self.C_u @ u).reshape(-1, 3, p)
        return Measurements(times=self.times, displacement=disp, velocity=vel,
                            displacement_points=self.displacement_points,
                            velocity_points=self.velocity_points)

    def predict(self, theta) -> Measurements:
        """Predicted displacement and velocity at the measurement points.

        Parameters
        ----------
        theta : mapping or array_like
            Values of the free parameters (``self.parameters``); the others
            keep their scene values.
        """
        if self.flow is not None and self.flow_perturbation == "mesh-derivative":
            return self._predict_mesh_derivative(theta)
        u, du = self.solve_displacement(theta)
        p = len(self.times)
        disp = (self.C_u @ u).reshape(-1, 3, p)
        vel = np.zeros((self.n_velocity, 3, p))
        if self.flow is not None:
            for j in range(p):
                v = self._base.velocity[j] + self.perturbation(j, u[:, j], du[:, j])
                vel[:, :, j] = (self.C_v @ v).reshape(-1, 3)
        return Measurements(times=self.times, displacement=disp, velocity=vel,
                            displacement_points=self.displacement_points,
                            velocity_points=self.velocity_points)
