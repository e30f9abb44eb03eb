"""The lumen moved with the wall: harmonic mesh motion and flow on the moved mesh."""

from __future__ import annotations

import dataclasses
from functools import cached_property

import numpy as np
import scipy.sparse.linalg as spla
from skfem import BilinearForm, FacetBasis, LinearForm, asm
from skfem.helpers import ddot, div, dot, grad

from ..mesh import RegionMesh
from .flow import FlowModel, FlowSolution

__all__ = ["MovingLumen"]

# scikit-fem's cached connectivity of a mesh (index arrays only; the mapping, which
# depends on the node locations, is not among them)
_TOPOLOGY = ("_facets", "_t2f", "_f2t", "_edges", "_t2e")


@BilinearForm
def _vector_laplace(u, v, w):
    return ddot(grad(u), grad(v))


def _times(a, b):
    """(a b)_ij = a_ik b_kj at every quadrature point."""
    return np.einsum("ik...,kj...->ij...", a, b)


def _trace(a):
    return a[0, 0] + a[1, 1] + a[2, 2]


@LinearForm
def _momentum_shape(v, w):
    """d/dh of mu grad u : grad v - p div v as the mesh moves by h m (u, p, v transported).

    With G = grad m: grad u -> grad u - h grad u G, dx -> (1 + h div m) dx.
    """
    G, gu, pk = w["m"].grad, w["uk"].grad, w["pk"]
    dm = _trace(G)
    gv = grad(v)
    viscous = ddot(gu, gv) * dm - ddot(_times(gu, G), gv) - ddot(gu, _times(gv, G))
    return w["mu"] * viscous - pk * (div(v) * dm - _trace(_times(gv, G)))


@LinearForm
def _continuity_shape(q, w):
    """d/dh of -q div u as the mesh moves by h m."""
    G, gu = w["m"].grad, w["uk"].grad
    return -q * (_trace(gu) * _trace(G) - _trace(_times(gu, G)))


@LinearForm
def _divergence_of_test_shape(v, w):
    """d/dh of -div v as the mesh moves by h m."""
    G = w["m"].grad
    return -(div(v) * _trace(G) - _trace(_times(grad(v), G)))


@LinearForm
def _end_pressure_shape(v, w):
    """d/dh of -n . v ds on a plane end that moves in its plane: ds -> (1 + h div_s m) ds."""
    G, n = w["m"].grad, w.n
    surface_div = _trace(G) - np.einsum("i...,ij...,j...->...", n, G, n)
    return -dot(n, v) * surface_div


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

    @cached_property
    def _end_bases(self) -> dict[str, FacetBasis]:
        """The velocity basis on the inlet and outlet facets, built once."""
        flow, mesh = self.flow, self.flow.region.mesh
        return {name: FacetBasis(mesh, flow.u.elem, facets=mesh.boundaries[name],
                                 intorder=flow.quadrature_order)
                for name in ("inlet", "outlet")}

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
                            p_in: float, p_out: float) -> tuple[np.ndarray, np.ndarray]:
        """Derivative of the Stokes residual at fixed dofs as the lumen moves by h ``d``.

        The residual r(h) = [A(h) u + B(h)^T p - (p_in - p_out) e_in(h); B(h) u] of the
        flow (``velocity``, ``pressure`` in the gauge p - p_out, as the solvers use it)
        on the mesh moved by the harmonic extension m of h ``d``, differentiated at
        h = 0. The forms are integrals over the reference element of the isoparametric
        map x(xi) + h m(xi), so the derivative is exact and assembled on the reference
        lumen: the Jacobian's derivative turns grad u into -grad u grad m and dx into
        div m dx (the shape derivative's volume form), and on the plane ends, which the
        mesh motion keeps in their planes, ds into the surface divergence of m.
        :meth:`residual_difference` is the same by moved meshes.

        Returns
        -------
        gauge : ndarray, (n_velocity_dofs + n_pressure_dofs,)
            dr/dh.
        uniform : ndarray, (n_velocity_dofs,)
            d/dh of B(h)^T 1 - e_in(h) - e_out(h): what a uniform unit pressure adds to the
            momentum residual (zero but at the wall dofs, where it is the pressure's push).
        """
        flow = self.flow
        ub, pb = flow.u, flow.p
        m = self.extend(d)
        fields = {"m": ub.interpolate(m), "uk": ub.interpolate(velocity)}
        momentum = asm(_momentum_shape, ub, pk=pb.interpolate(pressure), mu=flow.viscosity,
                       **fields)
        continuity = asm(_continuity_shape, pb, **fields)
        ends = {name: asm(_end_pressure_shape, fb, m=fb.interpolate(m))
                for name, fb in self._end_bases.items()}
        push = asm(_divergence_of_test_shape, ub, m=fields["m"]) - ends["inlet"] - ends["outlet"]
        return (np.concatenate([momentum - (p_in - p_out) * ends["inlet"], continuity]), push)

    def residual_difference(self, d: np.ndarray, velocity: np.ndarray, pressure: np.ndarray,
                            p_in: float, p_out: float, step: float
                            ) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`residual_derivative` by the central difference of two moved meshes.

        The residual evaluated on the lumen moved by +-``step`` times the extension of
        ``d``: the plain twin of the exact derivative (its error is O(step^2)).
        """
        out = []
        for h in (step, -step):
            out.append(self.moved_model(h * d).stokes_residual(velocity, pressure, p_in, p_out))
        return ((out[0][0] - out[1][0]) / (2 * step), (out[0][1] - out[1][1]) / (2 * step))

    def solve(self, d: np.ndarray, rate: np.ndarray | None, p_in: float, p_out: float
              ) -> tuple[FlowModel, FlowSolution]:
        """Stokes flow on the moved lumen; the wall moves with velocity ``rate`` (flow dofs)."""
        fm = self.moved_model(d)
        if fm.scene.config.blood.model != "stokes":
            raise ValueError("flow on a moved lumen is built for `blood.model` = 'stokes', "
                             f"but got {fm.scene.config.blood.model!r}")
        wall_velocity = None if rate is None else self.wall_only(rate)
        u, p = fm._solve_linear(fm.linearized(None), fm._load(p_in, p_out), np.zeros(fm.p.N),
                                wall_velocity)
        return fm, FlowSolution(u, p + p_out, p_in, p_out)
