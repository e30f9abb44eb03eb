r"""Full-order solid (wall + muscle): quasi-static, mixed displacement-pressure.

Small-strain linearization of the neo-Hookean wall about the reference state
(docs/model.md §2): find (u, p) with

    int 2 G eps(u):eps(v) - int p div v = - int_lumen p_l n.v      for all v
    - int q div u - int q p / lambda     = 0                        for all q

lambda = 2 G nu / (1 - 2 nu); at nu = 0.5 the second term vanishes and the
constraint div u = 0 holds exactly (no locking). Taylor-Hood P2-P1, the
pressure discontinuous across the wall/muscle interface (see
:mod:`bayesart.physics.spaces`). The problem is linear in the lumen pressure,
so it is solved once per unit pressure and scaled to each time instant.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
from skfem import BilinearForm, FacetBasis, LinearForm, asm
from skfem.helpers import ddot, div, dot, grad, sym_grad

from ..linalg import solve_sparse
from ..mesh import RegionMesh, generate_mesh, region_mesh, solid_volumes
from ..scene import Scene
from .assembly import ElasticityPattern, csr_positions, refill_numba, refill_numpy
from .checks import Resolution, check_small_strain, resolution
from .spaces import SolidSpaces, dof_components

__all__ = ["SolidModel", "SolidResult", "fixed_dofs", "solve_solid"]

END_FACES = ("wall_inlet", "wall_outlet", "muscle_inlet", "muscle_outlet")


@BilinearForm
def _elasticity(u, v, w):
    return 2.0 * w["G"] * ddot(sym_grad(u), sym_grad(v))


@BilinearForm
def _divergence(u, q, w):
    return -q * div(u)


@BilinearForm
def _weighted_mass(p, q, w):
    return w["c"] * p * q


@BilinearForm
def _follower_tangent(du, v, w):
    G = grad(du)
    divu = G[0, 0] + G[1, 1] + G[2, 2]
    GTn = np.einsum("ji...,j...->i...", G, w.n)
    return w["pl"] * dot(divu * w.n - GTn, v)


@LinearForm
def _pressure_load(v, w):
    return -dot(w.n, v)


@dataclass
class SolidModel:
    """The discrete solid of a scene, ready to be solved for any shear-modulus field.

    Build with :meth:`from_scene`. The saddle-point system

        [ K(G)  B^T  C^T ] [u]   [f]
        [ B    -M(G)  0  ] [p] = [0]
        [ C     0     0  ] [l]   [0]

    has a fixed sparsity pattern; :meth:`system` refills its stiffness part K(G)
    (numba by default) instead of re-running the generic assembly. ``C`` holds
    the rigid-body constraints (zero mean x/y translation and z rotation) that
    sliding ends with a free outer surface leave undetermined.
    """

    scene: Scene
    spaces: SolidSpaces
    backend: str = "numba"
    free: np.ndarray = field(init=False)
    dof_map: np.ndarray = field(init=False)

    @classmethod
    def from_scene(cls, scene: Scene, region: RegionMesh | None = None,
                   quadrature_order: int = 4, backend: str = "numba") -> SolidModel:
        """Mesh (or reuse ``region``) and set up the solid of ``scene``."""
        if backend not in ("numba", "numpy"):
            raise ValueError(f"`backend` must be 'numba' or 'numpy', but got {backend!r}")
        if region is None:
            raw = generate_mesh(scene)
            region = region_mesh(raw, solid_volumes(scene, raw))
        return cls(scene, SolidSpaces.build(region, quadrature_order), backend)

    def __post_init__(self) -> None:
        sc, sp_ = self.scene, self.spaces
        u = sp_.u
        nu = sp_.n_displacement
        comp = dof_components(u)
        self.component = comp
        fixed = self._dirichlet_dofs(comp)
        self.free = np.setdiff1d(np.arange(nu), fixed)
        self.dof_map = np.full(nu, -1, dtype=np.int64)
        self.dof_map[self.free] = np.arange(len(self.free))
        nf, npr = len(self.free), sp_.n_pressure
        layer = sp_.element_layer()
        names = sp_.region.volumes
        self.poisson = np.array([(sc.config.wall if n == "wall" else sc.config.muscle).poisson_ratio
                                 for n in names])[layer]
        # theta-independent blocks
        B = asm(_divergence, u, sp_.p).tocsr()[:, self.free]
        self.constraints = self._rigid_constraints()
        C = None if self.constraints is None else self.constraints[:, self.free]
        self.incompressible = bool(np.all(self.poisson == 0.5))
        nc = 0 if C is None else C.shape[0]
        M_ones = None
        if not self.incompressible:
            M_ones = asm(_weighted_mass, sp_.p, c=np.ones(sp_.p.dx.shape)).tocsr()
            M_ones.data[:] = 1.0
        # static part (B, C) and the union pattern (stiffness and pressure mass included)
        static = _blocks(None, B, C, None)
        full = _blocks(self._stiffness_pattern(), abs(B), None if C is None else abs(C), M_ones)
        full.data[:] = 1.0
        rows, cols = static.nonzero()
        self._static_data = np.zeros(full.nnz)
        self._static_data[csr_positions(full, rows, cols)] = np.asarray(static[rows, cols]).ravel()
        self._pattern = full
        self._n = (nf, npr, nc)
        self.elasticity = ElasticityPattern.build(sp_.scalar, u.element_dofs, full, self.dof_map)
        self._mass_slots = None
        if not self.incompressible:
            pe = sp_.p.element_dofs
            r = np.broadcast_to(pe[:, None, :], (4, 4, pe.shape[1])) + nf
            c = np.broadcast_to(pe[None, :, :], (4, 4, pe.shape[1])) + nf
            self._mass_slots = csr_positions(full, r.ravel(), c.ravel()).reshape(r.shape)
            self._phi = np.stack([np.asarray(b[0]) for b in sp_.p.basis])  # (4, E, Q)
        f = asm(_pressure_load, FacetBasis(sp_.region.mesh, u.elem,
                                           facets=sp_.region.mesh.boundaries["lumen_surface"],
                                           intorder=4))
        self.unit_load = f  # per Pa of lumen pressure, all dofs

    # --- set-up helpers -----------------------------------------------------------
    def _dirichlet_dofs(self, comp: np.ndarray) -> np.ndarray:
        return fixed_dofs(self.scene, self.spaces, comp)

    def _rigid_constraints(self) -> sp.csr_matrix | None:
        ld = self.scene.config.load
        if ld.outer == "fixed" or ld.ends == "clamped":
            return None

        rows = [asm(LinearForm(lambda v, w, k=k: _rigid(v, w)[k]), self.spaces.u)
                for k in range(3)]
        return sp.csr_matrix(np.vstack(rows))

    def _stiffness_pattern(self) -> sp.csr_matrix:
        ed = self.dof_map[self.spaces.u.element_dofs]
        r = np.broadcast_to(ed[:, None, :], (30, 30, ed.shape[1]))
        c = np.broadcast_to(ed[None, :, :], (30, 30, ed.shape[1]))
        keep = (r >= 0) & (c >= 0)
        n = len(self.free)
        K = sp.coo_matrix((np.ones(np.count_nonzero(keep)), (r[keep], c[keep])), shape=(n, n))
        return K.tocsr()

    # --- the shear-modulus field ------------------------------------------------
    def shear_modulus(self, theta: Mapping[str, float] | None = None) -> np.ndarray:
        """G at every quadrature point, shape (E, Q), Pa.

        The wall takes the field of docs/model.md §1 at ``theta`` (any of the stiffness
        parameters, in the scene's units as everywhere: alpha per length_unit^2; the
        scene's values for the rest, :meth:`~bayesart.scene.Scene.stiffness`); the
        muscle its constant modulus.
        """
        x = self.spaces.quadrature_points
        G = self.scene.stiffness(theta)(x)
        names = self.spaces.region.volumes
        if "muscle" in names:
            muscle = self.spaces.region.mesh.subdomains["muscle"]
            G[muscle] = self.scene.config.muscle.shear_modulus
        return G

    # --- the system ---------------------------------------------------------------
    @property
    def sizes(self) -> tuple[int, int, int]:
        """Free displacement dofs, pressure dofs and constraints of the saddle-point system."""
        return self._n

    @property
    def pattern(self) -> sp.csr_matrix:
        """The system's sparsity pattern (every entry any parameter can fill), ones as values."""
        return self._pattern

    @property
    def n_unknowns(self) -> int:
        """Size of the saddle-point system."""
        return self._pattern.shape[0]

    def stiffness_data(self, G: np.ndarray, backend: str | None = None) -> np.ndarray:
        """CSR data of the system matrix for the shear modulus ``G`` (E, Q)."""
        data = self._static_data.copy()
        refill = {"numba": refill_numba, "numpy": refill_numpy}[backend or self.backend]
        refill(self.elasticity, G, data)
        if self._mass_slots is not None:
            nu = self.poisson
            c = -((1 - 2 * nu) / (2 * nu))[:, None] / G  # -1/lambda
            w = c * self.spaces.p.dx
            local = np.einsum("ieq,jeq,eq->ije", self._phi, self._phi, w)
            np.add.at(data, self._mass_slots.ravel(), local.ravel())
        return data

    def system(self, G: np.ndarray, backend: str | None = None) -> sp.csr_matrix:
        """The saddle-point matrix for ``G`` (E, Q)."""
        A = self._pattern.copy()
        A.data = self.stiffness_data(G, backend)
        return A

    def generic_stiffness(self, G: np.ndarray) -> sp.csr_matrix:
        """K(G) on the free dofs by scikit-fem's generic assembly (the reference)."""
        K = asm(_elasticity, self.spaces.u, G=G).tocsr()
        return K[self.free][:, self.free]

    def solve(self, G: np.ndarray | None = None, lumen_pressure: float = 1.0
              ) -> tuple[np.ndarray, np.ndarray]:
        """Displacement (all dofs) and pressure under a uniform lumen pressure, Pa."""
        G = self.shear_modulus() if G is None else G
        A = self.system(G)
        nf, npr, nc = self._n
        rhs = np.zeros(A.shape[0])
        rhs[:nf] = lumen_pressure * self.unit_load[self.free]
        try:
            x = solve_sparse(A, rhs)
        except FloatingPointError:
            raise FloatingPointError(
                "the solid system is singular: check `[load]` ends/outer") from None
        u = np.zeros(self.spaces.n_displacement)
        u[self.free] = x[:nf]
        return u, x[nf:nf + npr]

    # --- outputs ---------------------------------------------------------------
    def mean_radial_displacement(self, u: np.ndarray, surface: str = "lumen_surface") -> float:
        """Area-weighted mean of u . e_r over a named surface, m."""
        mesh = self.spaces.region.mesh
        fb = FacetBasis(mesh, self.spaces.u.elem, facets=mesh.boundaries[surface], intorder=4)
        uh = fb.interpolate(u)
        x = fb.global_coordinates()
        r = np.sqrt(x[0] ** 2 + x[1] ** 2)
        ur = (uh[0] * x[0] + uh[1] * x[1]) / r
        return float(np.sum(ur * fb.dx) / np.sum(fb.dx))

    def lumen_facet_basis(self) -> FacetBasis:
        """Facet basis of the displacement on the lumen surface."""
        mesh = self.spaces.region.mesh
        return FacetBasis(mesh, self.spaces.u.elem, facets=mesh.boundaries["lumen_surface"],
                          intorder=4)

    def load_stiffness(self, pressure: np.ndarray | float) -> sp.csr_matrix:
        r"""Change of the lumen pressure force as the wall moves, on the free dofs.

        The force of a pressure on the moved wall, -int p J F^-T N . v dA,
        linearized about the reference state: its derivative in the
        direction du is -int p (div du N - grad du^T N) . v dA. The returned
        D is the negative of that derivative, so that (K + D) u = f holds to
        first order in the wall displacement. ``pressure`` is a number or its
        values at the quadrature points of :meth:`lumen_facet_basis`.
        """
        fb = self.lumen_facet_basis()
        pl = np.broadcast_to(np.asarray(pressure, dtype=float), fb.dx.shape)
        D = asm(_follower_tangent, fb, pl=np.ascontiguousarray(pl)).tocsr()
        return D[self.free][:, self.free]

    def nodal_displacement(self, u: np.ndarray) -> np.ndarray:
        """Displacement at the P2 nodes, shape (3, n_nodes)."""
        return u.reshape(-1, 3).T

    def max_strain(self, u: np.ndarray) -> float:
        """Largest |u| in the wall over the lumen radius, for the columns of ``u`` (dofs)."""
        u = np.asarray(u).reshape(self.spaces.n_displacement, -1)
        R = self.scene.radii[0]
        return max(self.max_displacement(u[:, k], "wall") for k in range(u.shape[1])) / R

    def resolution(self, alpha: float | None = None, warn: bool = True,
                   stacklevel: int = 2, center=None) -> Resolution:
        """Whether the mesh resolves exp(-alpha d^2) about ``center``.

        ``alpha`` in m^-2 and ``center`` in m (SI, as the field's); the scene's by
        default. Warns (:class:`~bayesart.physics.checks.UnderResolvedWarning`) with
        the element size that would resolve it when it does not.
        """
        field = self.scene.shear_modulus
        a = field.alpha if alpha is None else float(alpha)
        if field.G_s == field.G_0 and alpha is None:
            a = 0.0  # homogeneous: nothing to resolve
        mesh = self.spaces.region.mesh
        c = field.center if center is None else center
        return resolution(mesh.p, mesh.t, c, a, self.scene.unit, warn=warn,
                          stacklevel=stacklevel + 1)

    def max_displacement(self, u: np.ndarray, volume: str = "wall") -> float:
        """Largest |u| at the nodes of a volume, m."""
        nodes = np.unique(self.spaces.scalar.element_dofs[:, self.spaces.region.mesh.subdomains[volume]])
        return float(np.max(np.linalg.norm(self.nodal_displacement(u)[:, nodes], axis=0)))


def _blocks(K, B, C, M) -> sp.csr_matrix:
    """Assemble [[K, B^T, C^T], [B, M, 0], [C, 0, 0]] (missing blocks zero), sorted CSR."""
    nf, npr = B.shape[1], B.shape[0]
    K = sp.csr_matrix((nf, nf)) if K is None else K
    M = sp.csr_matrix((npr, npr)) if M is None else M
    if C is None:
        A = sp.bmat([[K, B.T], [B, M]], format="csr")
    else:
        A = sp.bmat([[K, B.T, C.T], [B, M, None], [C, None, None]], format="csr")
    A.sum_duplicates()
    A.sort_indices()
    return A


def _rigid(v, w):
    x, y = w.x[0], w.x[1]
    return v[0] + 0.0 * x, v[1] + 0.0 * x, -y * v[0] + x * v[1]


@dataclass(frozen=True)
class SolidResult:
    """Result of :func:`solve_solid`.

    Attributes
    ----------
    times : ndarray
        Measurement times, s.
    lumen_pressure : ndarray
        p(t) at those times, Pa.
    unit_displacement : ndarray
        Displacement dofs per Pa of lumen pressure, m/Pa.
    unit_pressure : ndarray
        Solid pressure dofs per Pa of lumen pressure.
    peak_pressure : float
        Largest lumen pressure of the cycle, Pa (thesis: 16 kPa).
    max_wall_displacement : float
        Largest |u| in the wall at the peak pressure, m.
    lumen_radial_displacement_mean : float
        Mean radial displacement of the lumen surface at the peak pressure, m.
    dofs : int
        Unknowns of the solid system.
    wall_time_s : float
    model : SolidModel
    """

    times: np.ndarray
    lumen_pressure: np.ndarray
    unit_displacement: np.ndarray
    unit_pressure: np.ndarray
    peak_pressure: float
    max_wall_displacement: float
    lumen_radial_displacement_mean: float
    dofs: int
    wall_time_s: float
    model: SolidModel

    def displacement(self, k: int) -> np.ndarray:
        """Displacement dofs at time index ``k``, m."""
        return self.lumen_pressure[k] * self.unit_displacement


def solve_solid(scene: Scene, theta: Mapping[str, float] | None = None,
                model: SolidModel | None = None) -> SolidResult:
    """Solve the full-order solid of ``scene`` under its lumen pressure p(t).

    Parameters
    ----------
    scene : Scene
    theta : mapping, optional
        Stiffness parameters in the scene's units (:meth:`~bayesart.scene.Scene.stiffness`;
        the scene's values by default).
    model : SolidModel, optional
        A model already set up for this scene (saves meshing and set-up).

    Returns
    -------
    SolidResult
    """
    start = time.perf_counter()
    model = SolidModel.from_scene(scene) if model is None else model
    field = scene.stiffness(theta)
    model.resolution(0.0 if field.G_s == field.G_0 else field.alpha, center=field.center)
    u, p = model.solve(model.shear_modulus(theta), lumen_pressure=1.0)
    peak = 2.0 * scene.config.load.pressure_amplitude
    check_small_strain(peak * model.max_strain(u))
    return SolidResult(
        times=scene.times,
        lumen_pressure=scene.pressure(scene.times),
        unit_displacement=u,
        unit_pressure=p,
        peak_pressure=peak,
        max_wall_displacement=peak * model.max_displacement(u, "wall"),
        lumen_radial_displacement_mean=peak * model.mean_radial_displacement(u),
        dofs=model.n_unknowns,
        wall_time_s=time.perf_counter() - start,
        model=model,
    )


def fixed_dofs(scene: Scene, spaces: SolidSpaces, comp: np.ndarray | None = None) -> np.ndarray:
    """The displacement dofs the scene's boundary conditions fix (sorted).

    The ends slide (only the axial component fixed) or are clamped; a fixed outer surface
    fixes all of its dofs. ``comp`` is :func:`dof_components` of ``spaces.u``.
    """
    ld = scene.config.load
    mesh = spaces.region.mesh
    u = spaces.u
    comp = dof_components(u) if comp is None else comp
    fixed = []
    for name in (n for n in END_FACES if n in mesh.boundaries):
        dofs = u.get_dofs(mesh.boundaries[name]).flatten()
        fixed.append(dofs if ld.ends == "clamped" else dofs[comp[dofs] == 2])
    if ld.outer == "fixed":
        fixed.append(u.get_dofs(mesh.boundaries["outer"]).flatten())
    return np.unique(np.concatenate(fixed)) if fixed else np.zeros(0, dtype=np.int64)
