r"""Full partitioned FSI: the check that the reduced (linearized) coupling is right.

At one measurement time: the solid (the same small-strain model) is loaded by
the force of the blood on the *moved* wall; the lumen mesh is moved by the
harmonic extension of the wall displacement; the flow is solved again on the
moved mesh, with the wall's velocity (the time derivative of the coupled
displacement) as its no-slip value; and the wall displacement is iterated to a
fixed point with Aitken's relaxation. The
measurements are then read on the moved meshes at the same points in space.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from ..linalg import solve_sparse
from ..measure import observation_matrix

if TYPE_CHECKING:
    from ..operators.full import FullOrderOperator

__all__ = ["PartitionedResult", "partitioned_fsi"]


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


def _fixed_point(operator: FullOrderOperator, A, scale: float, rate: np.ndarray | None,
                 d: np.ndarray, tol: float, max_iterations: int, time_index: int):
    """Coupled wall displacement at the end pressures times ``scale``, by Aitken iteration.

    ``rate`` is the wall velocity on the flow dofs, or None for (dw/w) times the iterate.
    """
    solid, interface = operator.solid, operator.interface
    p_in, p_out, w, dw = operator.end_pressures(time_index)
    lumen = operator.moving_lumen()
    nf = solid.sizes[0]
    residuals: list[float] = []
    r_prev, omega = None, 1.0
    u_solid = None
    for _ in range(max_iterations):
        fm, sol = lumen.solve(d, (dw / w) * d if rate is None else rate, scale * p_in,
                              scale * p_out)
        force = interface.to_solid(fm.wall_force(sol))
        rhs = np.zeros(A.shape[0])
        rhs[:nf] = force[solid.free]
        x = solve_sparse(A, rhs)
        u_solid = np.zeros(solid.spaces.n_displacement)
        u_solid[solid.free] = x[:nf]
        d_new = lumen.wall_only(interface.to_flow(u_solid))
        r = d_new - d
        residuals.append(float(np.linalg.norm(r) / max(np.linalg.norm(d_new), 1e-300)))
        if residuals[-1] <= tol:
            return d_new, u_solid, residuals
        if r_prev is not None:
            dr = r - r_prev
            omega = -omega * float(r_prev @ dr) / float(dr @ dr)
        d = d + omega * r
        r_prev = r
    raise RuntimeError(f"partitioned FSI did not converge in {max_iterations} iterations "
                       f"(last residual {residuals[-1]:.2e})")


def partitioned_fsi(operator: FullOrderOperator, theta, time_index: int, tol: float = 1e-10,
                    max_iterations: int = 30, rate_step: float = 1e-3) -> PartitionedResult:
    """Solve the coupled problem at ``operator.times[time_index]`` by partitioned iteration.

    The wall's velocity is the time derivative of the coupled displacement. The
    problem depends on time through the pressure scale w(t) (and the wall's
    velocity, a far smaller effect), so d'(t) = dw/dt dD/dw, with dD/dw the
    central difference of the coupled solutions at w (1 +- ``rate_step``). Those are
    solved with the first pass's velocity (dw / w) d; the final fixed point then
    uses the consistent velocity. (dw / w) d alone would be right for the part of
    d that is linear in the load, not for its second-order part, which grows as w^2.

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
    rate_step : float
        Relative step in the pressure scale for the wall's velocity (at a time
        where dw/dt = 0 the velocity is 0 and no extra solve is made).

    Raises
    ------
    RuntimeError
        When a fixed point is not reached in ``max_iterations``.
    """
    if operator.flow is None:
        raise ValueError("partitioned FSI needs blood flow: the scene has no velocity points")
    start = time.perf_counter()
    _, _, w, dw = operator.end_pressures(time_index)
    A = operator.solid.system(operator.shear_modulus(theta))
    zero = np.zeros(operator.flow.u.N)
    d, u_solid, residuals = _fixed_point(operator, A, 1.0, None, zero, tol, max_iterations,
                                         time_index)
    if abs(dw) * operator.scene.config.load.period > 1e-12 * w:  # the wall moves
        first = (dw / w) * d
        dp, _, _ = _fixed_point(operator, A, 1 + rate_step, first, d, tol, max_iterations,
                                time_index)
        dm, _, _ = _fixed_point(operator, A, 1 - rate_step, first, d, tol, max_iterations,
                                time_index)
        rate = dw * (dp - dm) / (2 * rate_step * w)
        d, u_solid, residuals = _fixed_point(operator, A, 1.0, rate, d, tol,
                                             max_iterations, time_index)
    else:
        rate = zero
    p_in, p_out, _, _ = operator.end_pressures(time_index)
    fm, sol = operator.moving_lumen().solve(d, rate, p_in, p_out)
    velocity = (observation_matrix(fm.u, operator.velocity_points, what="velocity point")
                @ sol.velocity).reshape(-1, 3)
    displacement = (operator.C_u @ u_solid).reshape(-1, 3)
    return PartitionedResult(displacement, velocity, u_solid, len(residuals), residuals,
                             time.perf_counter() - start)
