"""The base flow of the full-order operator and the linear maps built on it.

The blood's steady flow on the reference lumen at each time (Stokes: one flow scaled by
the waveform), the force it puts on the wall and that force's change as the wall moves
(the follower pressure), and the factorized linearized flow that carries the wall's
motion into the lumen. None of it depends on the wall's stiffness: it is built once
per operator.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from ..measure import observation_matrix
from ..physics.coupling import LumenInterface
from ..physics.flow import FlowModel
from ..physics.solid import SolidModel
from ..physics.waveform import waveform
from ..scene import Scene

__all__ = ["BaseFlow", "base_flow", "eulerian_change", "perturbation_matrix"]


@dataclass(frozen=True)
class BaseFlow:
    """What the perturbation needs of the base flow at each time."""

    velocity: list[np.ndarray]  # v0_j, flow dofs
    wall_gradient: list[np.ndarray]  # grad v0_j at the wall nodes, (n_wall, 3, 3)
    solvers: list  # factorized perturbation systems (one shared for Stokes)


def base_flow(scene: Scene, flow: FlowModel, solid: SolidModel, interface: LumenInterface):
    """The wall loads, their rates and load stiffness per time, the base flow, the wall nodes.

    Returns
    -------
    loads, rates : ndarray, (n_free, p)
        The base flow's force on the solid's free dofs at each time, and its rate.
    stiffness : list of sparse matrices
        The change of that force as the wall moves (the pressure on the moved wall).
    base : BaseFlow
    wall_nodes : ndarray
        The flow mesh's nodes on the lumen surface.
    """
    wall_nodes = np.unique(flow.wall_dofs // 3)
    ld = scene.config.load
    amp, drop = ld.pressure_amplitude, ld.axial_pressure_drop
    probe = []  # the pressure at the lumen's quadrature points, built on first use

    def wall_force(p_in, p_out):
        sol = flow.solve(p_in, p_out)
        return interface.to_solid(flow.wall_force(sol))[solid.free], sol

    def pressure_stiffness(pressure):
        """Load stiffness of the base-flow pressure field acting on the moving wall."""
        if not probe:
            fb = solid.lumen_facet_basis()
            xq = np.asarray(fb.global_coordinates()).reshape(3, -1)
            probe.extend([observation_matrix(flow.p, xq.T, what="lumen quadrature point"),
                          fb.dx.shape])
        return solid.load_stiffness((probe[0] @ pressure).reshape(probe[1]))

    loads, rates, velocities = [], [], []
    if scene.config.blood.model == "stokes":
        # Stokes is linear in the end pressures: every time is w(t) times one flow
        w, dw = waveform(scene, scene.times), waveform(scene, scene.times, 1)
        f1, s1 = wall_force(amp, amp - drop)
        D1 = pressure_stiffness(s1.pressure)
        stiffness = []
        for wj, dwj in zip(w, dw, strict=True):
            loads.append(wj * f1)
            rates.append(dwj * f1)
            velocities.append(wj * s1.velocity)
            stiffness.append(wj * D1)
        solvers = [perturbation_matrix(flow, None)] * len(w)
    else:
        h = 1e-4 * ld.period
        solvers, stiffness = [], []
        for t in scene.times:
            wj = waveform(scene, np.array([t, t - h, t + h]))
            f, sol = wall_force(amp * wj[0], (amp - drop) * wj[0])
            fm, _ = wall_force(amp * wj[1], (amp - drop) * wj[1])
            fp, _ = wall_force(amp * wj[2], (amp - drop) * wj[2])
            loads.append(f)
            rates.append((fp - fm) / (2 * h))
            velocities.append(sol.velocity)
            stiffness.append(pressure_stiffness(sol.pressure))
            solvers.append(perturbation_matrix(flow, sol.velocity, sol.stabilized))
    grads = [flow.nodal_gradient(v, wall_nodes) for v in velocities]
    return (np.array(loads).T, np.array(rates).T, stiffness, BaseFlow(velocities, grads, solvers),
            wall_nodes)


def perturbation_matrix(flow: FlowModel, v0: np.ndarray | None, stabilized: bool = False):
    """Factorized linearized flow (Stokes, or Oseen about v0) with Dirichlet wall dofs.

    ``stabilized``: v0 solves the stabilized equations, and the linearization includes
    their terms (the base flow's own discretization).

    Returns the SuperLU factorization of the kept block, the lifting block of the fixed
    dofs, and the kept dofs (free velocity, all pressure).
    """
    K = flow.linearized(v0, stabilized).tocsc()
    nu = flow.u.N
    keep = np.concatenate([flow.free, nu + np.arange(flow.p.N)])
    lu = spla.splu(K[keep][:, keep].tocsc(), permc_spec="COLAMD")
    lift = K[keep][:, flow.fixed].tocsr()
    return lu, lift, keep


def eulerian_change(C: sp.spmatrix, G: sp.spmatrix, dv: np.ndarray, motion: np.ndarray,
                    base: np.ndarray) -> np.ndarray:
    """C dv - grad v0(x) . m(x) at the points of the observation matrices C and G, (n, 3[, k]).

    ``dv`` and ``motion`` may hold k fields as columns; G gives the gradient rows
    ``9 i + 3 a + b`` and ``base`` is v0 (flow dofs).
    """
    grad = (G @ base).reshape(-1, 3, 3)
    if np.ndim(dv) == 1:
        m = (C @ motion).reshape(-1, 3)
        return (C @ dv).reshape(-1, 3) - np.einsum("nab,nb->na", grad, m)
    k = dv.shape[1]
    m = (C @ motion).reshape(-1, 3, k)
    return (C @ dv).reshape(-1, 3, k) - np.einsum("nab,nbk->nak", grad, m)
