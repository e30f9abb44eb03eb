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

A snapshot's solves need no factorization of its own (``snapshot_solver =
"krylov"``): GMRES preconditioned by the reference system's factorization, which the
error bound's Riesz solves hold anyway, starts from the reduced basis's own
prediction at the snapshot (the basis vectors keep their pressures for it), so that
the iterations only remove the part the basis misses. ``"direct"`` refills one
factorization per snapshot instead.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from ..linalg import Factorized, preconditioned_solve
from ..operators.full import FullOrderOperator
from ..operators.solid_solver import KRYLOV_RTOL
from ..scene.parameters import PARAMETERS
from .affine import AffineSolid, eim_check_error, si_row, spot_eim, spot_samples
from .bound import energy_bounds
from .coefficients import SPOT_PARAMETERS
from .pieces import Columns, Pieces, Projections, assemble, check_memory
from .structure import Structure, output_arrays

__all__ = ["BUILD_DEFAULTS", "DEFAULT_BOX", "REDUCED_PARAMETERS", "OfflineResult", "build_offline",
           "stage_summary", "training_grid"]

DEFAULT_BOX = {"G_s": (3e6, 1.5e7), "alpha": (0.2, 10.0), "G_0": (3e6, 1.5e7)}
"""Pa; per length_unit^2. The centre's box depends on the geometry: a plan gives it."""
REDUCED_PARAMETERS = PARAMETERS  # every stiffness parameter can be free
EIM_TOL = 1e-8
BUILD_DEFAULTS = {"max_size": 150, "n_train": 16, "snapshot_solver": "krylov"}
"""The options of :func:`build_offline` a build may set, at their defaults."""
SNAPSHOT_SOLVERS = ("krylov", "direct")


@dataclass
class OfflineResult:
    """Arrays of the reduced operator (all NumPy, saved as ``.npz``) and the build report."""

    arrays: dict[str, np.ndarray]
    report: dict


def free_block_at(pattern: sp.csr_matrix, positions: np.ndarray, nf: int
                  ) -> Callable[[np.ndarray], sp.csr_matrix]:
    """The [:nf, :nf] block of a matrix zero off ``positions`` of ``pattern``'s CSR data.

    The returned function takes the values at ``positions`` (sorted) and builds the block
    from them alone, explicit zeros dropped: the matrix that slicing the whole one gives,
    without a whole one per term (the wall's positions are a third of the solid's).
    """
    row_of = np.repeat(np.arange(pattern.shape[0]), np.diff(pattern.indptr))
    inside = (row_of[positions] < nf) & (pattern.indices[positions] < nf)
    kept = positions[inside]
    cols = pattern.indices[kept]
    indptr = np.concatenate([[0], np.cumsum(np.bincount(row_of[kept], minlength=nf))])

    def block(values: np.ndarray) -> sp.csr_matrix:
        A = sp.csr_matrix((np.asarray(values)[inside], cols.copy(), indptr.copy()),
                          shape=(nf, nf))
        A.eliminate_zeros()
        return A

    return block


def stage_summary(report: dict) -> str | None:
    """One line: the offline build's time by stage (None for an operator loaded from cache)."""
    stages = {k[6:-2].replace("_", " "): v for k, v in report.items()
              if k.startswith("stage_") and k.endswith("_s")}
    if not stages or report.get("offline_build_s") is None:
        return None
    build = report["offline_build_s"]
    parts = []
    for k, v in stages.items():
        extra = ""
        if k == "solid factorization" and report.get("greedy_steps"):
            if v == 0:
                continue  # Krylov snapshots: none
            n = int(report["greedy_steps"])
            extra = f", {n} snapshots, {v / n:.2f} s each"
        if k == "solid solves" and report.get("krylov_solves"):
            median = report.get("krylov_iterations_median")  # a tiled build's: the max only
            most = int(report["krylov_iterations_max"])
            its = (f"{median:.0f} iterations (median; max {most})" if median is not None
                   else f"at most {most} iterations")
            extra = f", {int(report['krylov_solves'])} Krylov solves of {its}"
        if k == "solid solves" and report.get("corrections_skipped"):
            extra += f", {int(report['corrections_skipped'])} correction solves skipped"
        parts.append(f"{k} {v:.1f} s ({100 * v / build:.0f} %{extra})")
    maps = report.get("output_maps_s", float("nan"))
    other = build - sum(stages.values()) - maps
    return ("offline build by stage: " + ", ".join(parts)
            + f", output maps {maps:.1f} s, the rest {other:.1f} s, of {build:.1f} s "
              f"(and the full-order set-up {report.get('full_order_setup_s', float('nan')):.1f} s "
              "before it)")


def training_grid(parameters: tuple[str, ...], box: dict[str, tuple[float, float]],
                  n: int) -> np.ndarray:
    """The greedy's candidates: ``n`` points per free parameter.

    A tensor grid for one or two free parameters (alpha log-spaced, the rest
    linear); for more, n^2 2^(k - 2) points of a scrambled Sobol sequence (seeded).
    """
    def axis(k, u):
        lo, hi = box[k]
        return lo * (hi / lo) ** u if k == "alpha" else lo + u * (hi - lo)

    if len(parameters) <= 2:
        u = np.linspace(0, 1, n)
        mesh = np.meshgrid(*[axis(k, u) for k in parameters], indexing="ij")
        return np.column_stack([m.ravel() for m in mesh])
    from scipy.stats import qmc

    U = qmc.Sobol(len(parameters), seed=0).random(n * n * 2 ** (len(parameters) - 2))
    return np.column_stack([axis(k, U[:, j]) for j, k in enumerate(parameters)])


def _orthonormalize(V: np.ndarray, s: np.ndarray, X: sp.csr_matrix, W: np.ndarray,
                    t: np.ndarray, tol: float = 1e-9):
    """``s`` made X-orthogonal to the columns of V and X-normalized, and the norm of its new part.

    ``W`` and ``t`` are the pressure (and constraint) parts of V's columns and of ``s``:
    they are combined alike, so that a basis vector with its part stays a combination of
    saddle-point solutions. The vector is None when the part not in span(V) is below
    ``tol`` of ``s``.
    """
    norm0 = np.sqrt(s @ (X @ s))
    if norm0 == 0:
        return None, 0.0
    for _ in range(2):
        c = V.T @ (X @ s)
        s, t = s - V @ c, t - W @ c
    norm = float(np.sqrt(s @ (X @ s)))
    return (None if norm <= tol * norm0 else (s / norm, t / norm)), norm


def _eim_tol(scene, box: dict, tol: float, spot_box: dict) -> float:
    """The EIM's tolerance: EIM_TOL for alpha alone (a short family), else what the bound needs.

    The field's EIM error enters the energy bound as contrast x error / beta, with the
    contrast max |G_s - G_0| / G_ref and beta the coercivity bound over the box: a fifth
    of ``tol`` from it keeps the greedy's target reachable, and no tighter (a moving spot
    needs hundreds of terms).
    """
    if list(spot_box) == ["alpha"]:
        return EIM_TOL
    G_ref = scene.config.wall.shear_modulus.G_0
    Gs = box.get("G_s", (scene.config.wall.shear_modulus.G_s,) * 2)
    G0 = box.get("G_0", (G_ref, G_ref))
    contrast = max(abs(Gs[1] - G0[0]), abs(Gs[0] - G0[1])) / G_ref
    beta = min(1.0, Gs[0] / G_ref, G0[0] / G_ref)
    return max(EIM_TOL, 0.2 * tol * beta / max(contrast, 1e-12))


def build_offline(op: FullOrderOperator, box: dict[str, tuple[float, float]], tol: float,
                  max_size: int = 150, n_train: int = 16, snapshot_solver: str = "krylov",
                  skip_corrections: bool = True,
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
    snapshot_solver : {"krylov", "direct"}
        How a snapshot's solid solves are done: GMRES preconditioned by the reference
        factorization from the basis's prediction, or a refilled factorization.
    skip_corrections : bool
        Leave out the solve of a correction b_i whose reduced approximation's error
        bound is already below the part that would let it join the basis (the basis is
        the same either way).
    progress : callable, optional
        Called with a line of text after each greedy step.
    """
    if snapshot_solver not in SNAPSHOT_SOLVERS:
        raise ValueError(f"`snapshot_solver` must be one of {SNAPSHOT_SOLVERS}, but got "
                         f"{snapshot_solver!r}")
    start = time.perf_counter()
    say = progress or (lambda s: None)
    sc = op.scene
    st = Structure(op)
    solid, nf = op.solid, st.nf
    G_0 = sc.config.wall.shear_modulus.G_0  # the reference wall modulus
    spot_box = {k: box[k] for k in SPOT_PARAMETERS if k in op.parameters}
    eim_error = 0.0
    eim_start = time.perf_counter()
    if spot_box:
        eim, magic_x = spot_eim(solid, spot_box, tol=_eim_tol(sc, box, tol, spot_box))
        aff = AffineSolid(solid, op.parameters, eim, magic_x)
        check = (spot_samples(sc, spot_box, 2001, 0) if list(spot_box) == ["alpha"]
                 else spot_samples(sc, spot_box, 1024, 1)[1::2])  # not the training points
        eim_error = eim_check_error(solid, eim, check)
        eim_B = eim.basis[eim.points]
    else:
        aff = AffineSolid(solid, op.parameters)
        magic_x, eim_B = np.zeros((0, 3)), np.ones((1, 1))
    eim_s = time.perf_counter() - eim_start
    say(f"affine solid: {aff.n_terms} term(s), EIM error {eim_error:.1e} [{eim_s:.0f} s]")
    pattern = solid.pattern

    def block(data):
        A = sp.csr_matrix((data, pattern.indices, pattern.indptr), shape=pattern.shape)
        return A[:nf, :nf].tocsr()

    # the free rows the wall's elements touch: the spot's terms are zero off them
    row_of = np.repeat(np.arange(pattern.shape[0]), np.diff(pattern.indptr))
    wall_rows = np.unique(row_of[aff.positions])
    wall_rows = wall_rows[wall_rows < nf]
    check_memory(nf, 1 + aff.n_terms, st.n_corrections, max_size,
                 aff.n_terms - int(aff.coef.wall_term), 2.5 * aff.terms.nbytes, len(wall_rows))

    term_block = free_block_at(pattern, aff.positions, nf)  # a term is zero off the wall
    Kq = [block(aff.base_data)] + [term_block(aff.terms[k]) for k in range(aff.n_terms)]
    X = block(aff.reference_data)  # the energy inner product: the wall at G_ref
    reference = Factorized(sp.csr_matrix((aff.reference_data, pattern.indices, pattern.indptr),
                                         shape=pattern.shape), symmetric=True)

    def riesz(R: np.ndarray) -> np.ndarray:
        rhs = np.zeros((pattern.shape[0], R.shape[1]))
        rhs[:nf] = R
        return reference.solve(rhs)[:nf]

    Q = len(Kq)
    nb = st.n_corrections
    # the residual's pieces g_n (f, K_q v_k, P_i v_k) as the columns of one growing array, in
    # the order they were added (``labels``), and their Gram matrix g_m . X^-1 g_n
    V = Columns(nf)
    W = Columns(pattern.shape[0] - nf)  # the basis vectors' pressures and constraints
    G = Pieces(nf, wall_rows)
    G.append(st.f1[:, None], dense=True)
    resp: dict[str, list[np.ndarray]] = {}
    labels = [("f", -1, -1)]
    gram = G.cross(riesz(st.f1[:, None]))
    proj = Projections(nf, Q, nb)
    size_peak = None
    train = training_grid(op.parameters, box, n_train)
    history = []
    chosen = []

    def si_rows(T):
        return np.array([si_row(sc, dict(zip(op.parameters, t, strict=True))) for t in T])

    def coefficients(T):
        """[1, c(theta)] for each row of free values, and the rows' G_s and G_0."""
        P = si_rows(T)
        return np.column_stack([np.ones(len(P)), aff.coef.batch(P)]), P[:, 0], P[:, 5]

    train_c, train_Gs, train_G0 = coefficients(train)
    theta = np.array([np.sqrt(lo * hi) if k == "alpha" else 0.5 * (lo + hi)
                      for k, (lo, hi) in ((k, box[k]) for k in op.parameters)])
    stages = dict.fromkeys(("solid_system", "solid_factorization", "solid_solves",
                            "responses", "projections", "riesz", "gram", "bound"),
                           0.0)

    def timed(stage, fn, *args):
        t0 = time.perf_counter()
        out = fn(*args)
        stages[stage] += time.perf_counter() - t0
        return out

    def add(vector, size_peak):
        v, pressure = vector  # the displacement part and its pressure and constraints
        V.append(v[:, None])
        W.append(pressure[:, None])
        k = V.size - 1
        r = timed("responses", st.responses, v, size_peak / np.max(np.abs(v)))
        for key, val in r.items():
            if not key.startswith("P"):  # the correction loads are kept by ``proj``
                resp.setdefault(key, []).append(val)
        KVk = timed("projections", lambda: np.column_stack([Kq[q] @ v for q in range(Q)]))
        Pk = np.column_stack([r[f"P{i}"] for i in range(nb)])
        timed("projections", proj.add, V.array, KVk, Pk)
        G.append(KVk[:, :1], dense=True)  # the base: the whole solid
        G.append(KVk[:, 1:], dense=False)  # the terms: the wall only
        labels.extend(("K", q, k) for q in range(Q))
        G.append(Pk, dense=True)
        labels.extend(("P", i, k) for i in range(nb))

    def grow_gram(gram, n_old):
        """The Gram matrix with the residual pieces added since column ``n_old``."""
        if G.size == n_old:
            return gram
        z_new = timed("riesz", riesz, G.columns(n_old))
        return timed("gram", _grown, gram, G, z_new, n_old)

    fact = None
    iterations = []
    skipped = 0
    while True:
        # --- full-order snapshot at theta --------------------------------------
        full_theta = dict(zip(op.parameters, theta, strict=True))
        A = timed("solid_system", solid.system, op.shear_modulus(full_theta))
        (c_theta,), (Gs,), (G0,) = coefficients(theta[None])
        if snapshot_solver == "direct":
            # the solid's saddle point is symmetric; its pattern is analysed once, the
            # factors refilled at each snapshot
            if fact is None:
                fact = timed("solid_factorization", Factorized, A, True)
            else:
                timed("solid_factorization", fact.refactorize, A)

        def solve(R, A=A, c=c_theta, fact=fact):
            """A^-1 [R; 0] (all dofs), from the basis's prediction when by Krylov."""
            rhs = np.zeros((pattern.shape[0], R.shape[1]))
            rhs[:nf] = R
            if fact is not None:
                return timed("solid_solves", fact.solve, rhs)
            guess = None
            if V.size:
                Ar = proj.A[0] + np.tensordot(c[1:], proj.A[1:], 1)
                y = np.linalg.solve(Ar, V.array.T @ R)
                guess = np.vstack([V.array @ y, W.array @ y])
            result = timed("solid_solves", preconditioned_solve, A, reference, rhs, guess,
                           KRYLOV_RTOL)
            iterations.extend(result.iterations)
            return result.x

        a_full = solve(st.f1[:, None])[:, 0]
        a = a_full[:nf]
        if size_peak is None:
            size_peak = float(np.max(np.abs(a))) * 2.0  # peak load: w = 2
        chosen.append(theta.tolist())
        n_step = V.size

        v, _ = _orthonormalize(V.array, a, X, W.array, a_full[nf:])
        n_old = G.size
        if v is not None:
            add(v, size_peak)
        gram = grow_gram(gram, n_old)
        # the corrections' loads P_i a from the basis vectors' responses (all linear in a;
        # a lies in the span now), then b_i = A^-1 P_i a: only the part of b_i that matters at
        # the target joins the basis (b_i enters the displacement with a factor ~ |a| / R).
        # That part is at most the reduced b_i's error, whose bound the Gram matrix gives:
        # a b_i that could not join is not solved for
        coords = V.array.T @ (X @ a)
        norm_a = float(np.sqrt(a @ (X @ a)))
        index = {lab: n for n, lab in enumerate(labels)}
        needed = [i for i in range(nb) if not skip_corrections or _correction_bound(
            proj, gram, index, coords, i, c_theta, Gs, G0, G_0, eim_error) > 0.1 * tol * norm_a]
        skipped += nb - len(needed)
        loads = [proj.loads[i].array @ coords for i in needed]
        n_old = G.size
        for b in (solve(np.column_stack(loads)).T if loads else ()):
            v, rest = _orthonormalize(V.array, b[:nf], X, W.array, b[nf:])
            if v is not None and rest > 0.1 * tol * norm_a:
                add(v, size_peak)
        gram = grow_gram(gram, n_old)
        added = V.size - n_step
        arrays = timed("gram", assemble, st, V.array, proj, labels, gram, nb, Q)
        # --- bound over the training grid ---------------------------------------
        bounds = timed("bound", energy_bounds, arrays, train_c, train_Gs, train_G0, G_0,
                       eim_error)
        worst = int(np.argmax(bounds))
        history.append(float(bounds[worst]))
        say(f"basis {V.size:3d} (+{added}): max relative energy bound {bounds[worst]:.2e} "
            f"[{time.perf_counter() - start:.0f} s]")
        if bounds[worst] <= tol or V.size + nb + 1 > max_size or added == 0:
            break
        theta = train[worst]
    V = V.array
    r = V.shape[1]
    # the flow fields of the velocity maps: the outputs at any points are read from them
    fields = (np.array([np.column_stack(resp[m]) for m in st.maps]) if st.maps
              else np.zeros((0, 0, r)))
    motion = np.column_stack(resp["mesh_motion"]) if "mesh" in st.maps else np.zeros((0, r))
    outputs_start = time.perf_counter()
    arrays.update(output_arrays(st, V, fields, motion, reference))
    outputs_s = time.perf_counter() - outputs_start
    arrays["gamma"] = _correction_norms(st, arrays, V, X, riesz)
    reference.free()
    if fact is not None:
        fact.free()
    arrays.update({
        "eim_B": eim_B, "eim_x": magic_x, "eim_error": np.array(eim_error),
        "G_0": np.array(G_0), "maps": np.array(st.maps, dtype="U16"), "kind": np.array(st.kind),
        "V": V, "flow_fields": fields, "mesh_motion": motion,
        "base_unit": st.base_unit if op.flow is not None else np.zeros(0),
        "training_theta": train, "chosen_theta": np.array(chosen),
        "trained_box": np.array([box[k] for k in op.parameters], dtype=float),
        "greedy_history": np.array(history),
    })
    report = {"basis_size": int(V.shape[1]), "eim_terms": int(len(magic_x)),
              "eim_error": eim_error, "training_bound": history[-1],
              "greedy_steps": len(history), "offline_build_s": time.perf_counter() - start,
              "output_maps_s": outputs_s,
              "full_order_setup_s": op.setup_time_s, "snapshot_solver": snapshot_solver,
              "corrections_skipped": skipped,
              **({"krylov_solves": len(iterations),
                  "krylov_iterations_median": float(np.median(iterations)),
                  "krylov_iterations_max": int(max(iterations))} if iterations else {}),
              **{f"stage_{k}_s": v for k, v in stages.items()}, "stage_affine_terms_s": eim_s}
    return OfflineResult(arrays, report)


def _grown(gram: np.ndarray, pieces: Pieces, z_new: np.ndarray, n_old: int) -> np.ndarray:
    """The Gram matrix of ``pieces`` from that of its first ``n_old`` and the new Riesz vectors."""
    cross = pieces.cross(z_new)  # (n, n_new)
    n = pieces.size
    grown = np.zeros((n, n))
    grown[:n_old, :n_old] = gram
    grown[:, n_old:] = cross
    grown[n_old:, :n_old] = cross[:n_old].T
    return 0.5 * (grown + grown.T)


def _correction_bound(proj, gram, index, coords, i, c, Gs, G0, G_ref, eim_error) -> float:
    """Bound on the energy error of the reduced b_i = A_r^-1 V^T P_i a at the coefficients c.

    The load P_i a = sum_k coords_k P_i v_k and K_q v_k are columns of the Gram matrix
    (``index``: their positions), so the residual's dual norm is exact, as in
    :func:`energy_bounds`; it bounds the part of the full b_i outside the basis.
    """
    r = len(coords)
    Ar = proj.A[0] + np.tensordot(c[1:], proj.A[1:], 1)
    cb = np.linalg.solve(Ar, proj.P[i] @ coords)
    w = np.zeros(gram.shape[0])
    for k in range(r):
        w[index[("P", i, k)]] = coords[k]
        for q in range(len(c)):
            w[index[("K", q, k)]] -= c[q] * cb[k]
    res2 = max(float(w @ gram @ w), 0.0)
    beta = min(1.0, Gs / G_ref, G0 / G_ref)
    return (np.sqrt(res2) + abs(Gs - G0) / G_ref * eim_error * np.linalg.norm(cb)) / beta


def _correction_norms(st: Structure, arrays: dict, V: np.ndarray, X: sp.csr_matrix, riesz,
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
