"""The lumen moved with the wall: harmonic mesh motion and flow on the moved mesh."""

from __future__ import annotations

import dataclasses

import numpy as np
import scipy.sparse.linalg as spla
from skfem import BilinearForm, asm
from skfem.helpers import ddot, grad

from ..mesh import RegionMesh
from .flow import FlowModel, FlowSolution

__all__ = ["MovingLumen"]

# scikit-fem's cached connectivity of a mesh (index arrays only; the mapping, which
# depends on the node locations, is not among them)
_TOPOLOGY = ("_facets", "_t2f", "_f2t", "_edges", "_t2e")


@BilinearForm
def _vector_laplace(u, v, w):
    return ddot(grad(u), grad(v))


class MovingLumen:
    """Flow in the lumen after the wall has moved by a displacement d.

    The lumen mesh follows the wall by the harmonic (vector Laplace)
    extension of d; the inlet and outlet stay in their planes. The flow is
    solved on the moved mesh with no slip on the moving wall (velocity
    ``rate * d``).
    """

    def __init__(self, flow: FlowModel):
        self.flow = flow
        mesh, ub = flow.region.mesh, flow.u
        K = asm(_vector_laplace, ub).tocsr()
        ends = np.concatenate([ub.get_dofs(mesh.boundaries[n]).flatten()
                               for n in ("inlet", "outlet")])
        self.fixed = np.union1d(flow.wall_dofs, ends[flow.component[ends] == 2])
        self.free = np.setdiff1d(np.arange(ub.N), self.fixed)
        self._lu = spla.splu(K[self.free][:, self.free].tocsc(), permc_spec="COLAMD")
        self._lift = K[self.free][:, self.fixed]

    def wall_only(self, vector: np.ndarray) -> np.ndarray:
        """Keep the wall dofs of a flow-dof vector, zero the rest."""
        out = np.zeros_like(vector)
        out[self.flow.wall_dofs] = vector[self.flow.wall_dofs]
        return out

    def extend(self, d: np.ndarray) -> np.ndarray:
        """Mesh displacement (flow dofs) that equals ``d`` on the wall."""
        x = self.wall_only(d)
        x[self.free] = self._lu.solve(-(self._lift @ x[self.fixed]))
        return x

    def moved_model(self, d: np.ndarray) -> FlowModel:
        """The flow model on the mesh moved with wall displacement ``d``."""
        flow = self.flow
        nodes = flow.node_locations() + flow.nodal_velocity(self.extend(d))
        mesh = flow.region.mesh
        moved = dataclasses.replace(mesh, doflocs=np.ascontiguousarray(nodes))
        cached = vars(mesh)
        for name in _TOPOLOGY:  # the connectivity does not move: reuse what the mesh found
            if name in cached:
                setattr(moved, name, cached[name])
        return FlowModel(flow.scene, RegionMesh(moved, flow.region.volumes, flow.region.quality))

    def residual_derivative(self, d: np.ndarray, velocity: np.ndarray, pressure: np.ndarray,
                            p_in: float, p_out: float, step: float
                            ) -> tuple[np.ndarray, np.ndarray]:
        """Derivative of the Stokes residual at fixed dofs as the lumen moves by h ``d``.

        The residual r(h) = [A(h) u + B(h)^T p - (p_in - p_out) e_in(h); B(h) u] of the
        flow (``velocity``, ``pressure`` in the gauge p - p_out, as the solvers use it)
        on the mesh moved by the harmonic extension of h ``d``, differentiated at h = 0
        by the central difference of step ``step``.

        Returns
        -------
        gauge : ndarray, (n_velocity_dofs + n_pressure_dofs,)
            dr/dh.
        uniform : ndarray, (n_velocity_dofs,)
            d/dh of B(h)^T 1 - e_in(h) - e_out(h): what a uniform unit pressure adds to the
            momentum residual (zero but at the wall dofs, where it is the pressure's push).
        """
        out = []
        for h in (step, -step):
            out.append(self.moved_model(h * d).stokes_residual(velocity, pressure, p_in, p_out))
        return ((out[0][0] - out[1][0]) / (2 * step), (out[0][1] - out[1][1]) / (2 * step))

    def solve(self, d: np.ndarray, rate: np.ndarray | None, p_in: float, p_out: float
              ) -> tuple[FlowModel, FlowSolution]:
        """Stokes flow on the moved lumen; the wall moves with velocity ``rate`` (flow dofs)."""
        fm = self.moved_model(d)
        if fm.scene.values["blood"]["model"] != "stokes":
            raise ValueError("flow on a moved lumen is built for `blood.model` = 'stokes', "
                             f"but got {fm.scene.values['blood']['model']!r}")
        wall_velocity = None if rate is None else self.wall_only(rate)
        u, p = fm._solve_linear(fm.A, fm._load(p_in, p_out), np.zeros(fm.p.N), wall_velocity)
        return fm, FlowSolution(u, p + p_out, p_in, p_out)
