r"""Full partitioned FSI: the check that the reduced (linearized) coupling is right.

At one measurement time: the solid (the same small-strain model) is loaded by
the force of the blood on the *moved* wall; the lumen mesh is moved by the
harmonic extension of the wall displacement; the flow is solved again on the
moved mesh, with the wall's velocity as its no-slip value; and the wall
displacement is iterated to a fixed point with Aitken's relaxation. The
measurements are then read on the moved meshes at the same points in space.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass

import numpy as np
import scipy.sparse.linalg as spla
from skfem import BilinearForm, asm
from skfem.helpers import ddot, grad

from ..linalg import solve_sparse
from ..measure import observation_matrix
from ..mesh import RegionMesh
from .flow import FlowModel, FlowSolution

__all__ = ["PartitionedResult", "partitioned_fsi"]


@BilinearForm
def _vector_laplace(u, v, w):
    return ddot(grad(u), grad(v))


@dataclass(frozen=True)
class PartitionedResult:
    """Result of :func:`partitioned_fsi` at one time.

    Attributes
    ----------
    displacement : ndarray, shape (n_u, 3)
        At the displacement points, m.
    velocity : ndarray, shape (n_v, 3)
        At the velocity points (fixed in space), m/s.
    solid_displacement : ndarray
        Solid displacement dofs, m.
    iterations : int
        Fixed-point iterations to reach ``tol``.
    residuals : list of float
        Relative size of each fixed-point residual.
    wall_time_s : float
    """

    displacement: np.ndarray
    velocity: np.ndarray
    solid_displacement: np.ndarray
    iterations: int
    residuals: list[float]
    wall_time_s: float


def partitioned_fsi(operator, theta, time_index: int, tol: float = 1e-10,
                    max_iterations: int = 30) -> PartitionedResult:
    """Solve the coupled problem at ``operator.times[time_index]`` by partitioned iteration.

    Parameters
    ----------
    operator : FullOrderOperator
        Supplies the scene, meshes, solid model and measurement points.
    theta : mapping or array_like
        Free parameters, as for ``operator.predict``.
    time_index : int
    tol : float
        Stop when the wall-displacement residual is below ``tol`` times the
        wall displacement.
    max_iterations : int

    Raises
    ------
    RuntimeError
        When the fixed point is not reached in ``max_iterations``.
    """
    if operator.flow is None:
        raise ValueError("partitioned FSI needs blood flow: the scene has no velocity points")
    start = time.perf_counter()
    scene, flow0, solid = operator.scene, operator.flow, operator.solid
    t = operator.times[time_index]
    T = scene.values["load"]["period"]
    w = 1.5 - 0.5 * np.cos(2 * np.pi * t / T)
    dw = (np.pi / T) * np.sin(2 * np.pi * t / T)
    ld = scene.values["load"]
    p_in = ld["pressure_amplitude"] * w
    p_out = (ld["pressure_amplitude"] - ld["axial_pressure_drop"]) * w
    A = solid.system(operator.shear_modulus(theta))
    nf = solid._n[0]

    # harmonic extension of the wall displacement into the lumen (ends stay planar)
    mesh0 = flow0.region.mesh
    ub = flow0.u
    K = asm(_vector_laplace, ub).tocsr()
    ends = np.concatenate([ub.get_dofs(mesh0.boundaries[n]).flatten() for n in ("inlet", "outlet")])
    fixed = np.union1d(flow0.wall_dofs, ends[flow0.component[ends] == 2])
    free = np.setdiff1d(np.arange(ub.N), fixed)
    extension = spla.splu(K[free][:, free].tocsc(), permc_spec="COLAMD")
    K_free_fixed = K[free][:, fixed]

    def extend(d_wall_flow: np.ndarray) -> np.ndarray:
        x = d_wall_flow.copy()
        x[free] = extension.solve(-(K_free_fixed @ x[fixed]))
        return x

    def moved_flow(mesh_disp: np.ndarray) -> FlowModel:
        nodes = flow0.node_locations() + flow0.nodal_velocity(mesh_disp)  # (3, n_nodes)
        moved = dataclasses.replace(mesh0, doflocs=np.ascontiguousarray(nodes))
        region = RegionMesh(moved, flow0.region.volumes, flow0.region.quality)
        return FlowModel(scene, region)

    interface = operator.interface
    d = np.zeros(ub.N)  # wall displacement on flow dofs
    residuals: list[float] = []
    r_prev, omega = None, 1.0
    u_solid = None
    for _ in range(max_iterations):
        fm = moved_flow(extend(d))
        sol = _solve_with_moving_wall(fm, p_in, p_out, d, dw / w)
        force = interface.to_solid(fm.wall_force(sol))
        rhs = np.zeros(A.shape[0])
        rhs[:nf] = force[solid.free]
        x = solve_sparse(A, rhs)
        u_solid = np.zeros(solid.spaces.n_displacement)
        u_solid[solid.free] = x[:nf]
        d_new = _wall_only(interface.to_flow(u_solid), flow0.wall_dofs)
        r = d_new - d
        residuals.append(float(np.linalg.norm(r) / max(np.linalg.norm(d_new), 1e-300)))
        if residuals[-1] <= tol:
            d = d_new
            break
        if r_prev is not None:
            dr = r - r_prev
            omega = -omega * float(r_prev @ dr) / float(dr @ dr)
        d = d + omega * r
        r_prev = r
    else:
        raise RuntimeError(f"partitioned FSI did not converge in {max_iterations} iterations "
                           f"(last residual {residuals[-1]:.2e})")
    fm = moved_flow(extend(d))
    sol = _solve_with_moving_wall(fm, p_in, p_out, d, dw / w)
    velocity = (observation_matrix(fm.u, operator.velocity_points, what="velocity point")
                @ sol.velocity).reshape(-1, 3)
    displacement = (operator.C_u @ u_solid).reshape(-1, 3)
    return PartitionedResult(displacement, velocity, u_solid, len(residuals), residuals,
                             time.perf_counter() - start)


def _wall_only(vector: np.ndarray, wall_dofs: np.ndarray) -> np.ndarray:
    out = np.zeros_like(vector)
    out[wall_dofs] = vector[wall_dofs]
    return out


def _solve_with_moving_wall(fm: FlowModel, p_in: float, p_out: float, d: np.ndarray,
                            rate: float) -> FlowSolution:
    """The scene's flow on a moved mesh, the wall moving with velocity rate * d."""
    wall_velocity = rate * _wall_only(d, fm.wall_dofs)
    if fm.scene.values["blood"]["model"] == "navier-stokes":
        raise NotImplementedError("partitioned FSI with Navier-Stokes flow is not built yet")
    u, p = fm._solve_linear(fm.A, fm._load(p_in, p_out), np.zeros(fm.p.N), wall_velocity)
    return FlowSolution(u, p, p_in, p_out)
