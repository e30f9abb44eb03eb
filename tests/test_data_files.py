"""Measured data files: the long table, its four formats, the observation operator, bad files."""

import math

import numpy as np
import pytest
import scipy.sparse as sp
from conftest import COARSE, MODELS
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bayesart import load_scene
from bayesart.likelihood import GaussianMisfit
from bayesart.measure import Measurements
from bayesart.measure.files import load_data, write_csv, write_npz, write_vtu
from bayesart.measure.observation import Observation, Rows
from bayesart.measure.table import DataFileError, sample_volume_rule

SCENE = load_scene(MODELS / "coronary.toml", COARSE)


def valid_table(rng, n_u=6, n_v=5, times=(0.25, 0.5, 0.75), sigma=True):
    """A long table of the coarse scene: wall points with x, y components, velocity beams."""
    rows = {c: [] for c in ("modality", "time", "x", "y", "z", "component", "value", "sigma",
                            "bx", "by", "bz", "sample_radius")}

    def add(m, t, x, comp, value, s, b=(math.nan,) * 3, radius=0.0):
        for c, v in zip(("modality", "time", "x", "y", "z", "component", "value", "sigma",
                         "bx", "by", "bz", "sample_radius"),
                        (m, t, *x, comp, value, s, *b, radius), strict=True):
            rows[c].append(v)

    for _ in range(n_u):
        r, th, z = rng.uniform(1.3, 1.7), rng.uniform(0, 2 * np.pi), rng.uniform(1, 12)
        x = (r * np.cos(th), r * np.sin(th), z)
        for t in times:
            for comp in ("x", "y"):
                add("displacement", t, x, comp, rng.normal() * 1e-6,
                    1e-7 * rng.uniform(0.5, 2) if sigma else math.nan)
    beam = np.array([np.sin(np.pi / 3), 0.0, np.cos(np.pi / 3)]) * 2.0  # normalised on reading
    for _ in range(n_v):
        r, th, z = rng.uniform(0, 0.5), rng.uniform(0, 2 * np.pi), rng.uniform(1, 12)
        x = (r * np.cos(th), r * np.sin(th), z)
        for t in times:
            add("velocity", t, x, "beam", rng.normal() * 0.1,
                1e-2 if sigma else math.nan, tuple(beam), 0.5)
    return {c: np.array(v, dtype=str if c in ("modality", "component") else float)
            for c, v in rows.items()}


@pytest.fixture
def table(rng):
    return valid_table(rng)


def test_the_sample_volume_rule_averages_quintics_exactly():
    x, w = sample_volume_rule()
    assert np.all(np.linalg.norm(x, axis=1) < 1) and abs(w.sum() - 1) < 1e-15
    # means over the unit ball: x^2 -> 1/5, x^4 -> 3/35, x^2 y^2 -> 1/35, odd -> 0
    for f, mean in ((x[:, 0] ** 2, 1 / 5), (x[:, 2] ** 4, 3 / 35),
                    (x[:, 0] ** 2 * x[:, 1] ** 2, 1 / 35), (x[:, 0] ** 3 * x[:, 1] ** 2, 0.0),
                    (x[:, 1] ** 5, 0.0), (x[:, 0] * x[:, 1] * x[:, 2], 0.0)):
        assert abs(w @ f - mean) < 1e-15


def test_the_four_formats_give_the_same_observation(table, tmp_path):
    paths = [write_csv(tmp_path / "d.csv", table), write_npz(tmp_path / "d.npz", table),
             write_vtu(tmp_path / "d.vtu", table), write_vtu(tmp_path / "d.vtp", table)]
    obs = [load_data(p, SCENE).observed for p in paths]
    for o in obs[1:]:
        assert np.array_equal(o.times, obs[0].times)
        for m in ("displacement", "velocity"):
            assert np.array_equal(getattr(o, f"{m}_points"), getattr(obs[0], f"{m}_points"))
            a, b = o.rows(m), obs[0].rows(m)
            assert (a.matrix != b.matrix).nnz == 0
            assert np.array_equal(a.value, b.value) and np.array_equal(a.sigma, b.sigma)


def test_rows_are_the_functionals_the_table_names(rng, tmp_path):
    t = valid_table(rng, n_u=3, n_v=2, times=(0.5, 1.0))
    scene = SCENE.with_values({"measurements.reference_time": 0.25})
    data = load_data(write_csv(tmp_path / "d.csv", t), scene)
    obs = data.observed
    assert np.array_equal(obs.times, [0.25, 0.5, 1.0])  # the reference time joins the times
    # a linear velocity field v(x) = A x + c and any displacement field
    A, c = rng.standard_normal((3, 3)), rng.standard_normal(3)
    vp = obs.velocity_points
    vel = np.repeat(((vp @ A.T) + c)[:, :, None], 3, axis=2)
    disp = rng.standard_normal((len(obs.displacement_points), 3, 3))
    pu, pv = obs.predicted(Measurements(obs.times, disp, vel, obs.displacement_points, vp))
    # the sample volume lies inside the lumen: its mean of a linear field is the centre's value
    i = np.flatnonzero(t["modality"] == "velocity")
    b = np.column_stack([t["bx"], t["by"], t["bz"]])[i]
    b /= np.linalg.norm(b, axis=1)[:, None]
    centre = np.column_stack([t["x"], t["y"], t["z"]])[i] * SCENE.unit
    assert np.allclose(pv, np.einsum("ka,ka->k", b, centre @ A.T + c), rtol=1e-12, atol=1e-12)
    # a displacement x-component at t is u_x(t) - u_x(0.25) at the point
    k = 0
    x = np.array([t["x"][k], t["y"][k], t["z"][k]]) * SCENE.unit
    ip = int(np.argmin(np.linalg.norm(obs.displacement_points - x, axis=1)))
    j = list(obs.times).index(t["time"][k])
    assert pu[0] == pytest.approx(disp[ip, 0, j] - disp[ip, 0, 0], rel=1e-14)
    # per-entry sds: reference variance 1 / mean(1 / sigma^2), weights sigma_ref^2 / sigma^2
    s = t["sigma"][t["modality"] == "displacement"]
    assert data.noise["displacement"] == pytest.approx(1 / np.mean(1 / s**2), rel=1e-14)
    assert np.allclose(obs.displacement.weights * s**2, data.noise["displacement"])


def test_missing_values_are_left_out_and_counted(table, tmp_path):
    table["value"][[0, 3, 7]] = np.nan
    data = load_data(write_csv(tmp_path / "d.csv", table), SCENE)
    n_u = int(np.sum(table["modality"] == "displacement"))
    assert data.counts["displacement"] == {"entries": n_u, "used": n_u - 3}
    assert data.n_entries["displacement"] == n_u - 3


def _random_rows(rng, n, p, K, scale):
    S = sp.random(K, 3 * n * p, density=4 / (3 * n * p), random_state=rng.integers(1 << 31),
                  data_rvs=lambda k: rng.standard_normal(k), format="csr")
    return Rows(S, scale * rng.standard_normal(K), scale * rng.uniform(0.05, 0.2, K))


def test_weighted_rows_give_the_gaussian_density_and_its_fisher_information(rng):
    """Per-entry sds: the misfit's log-likelihood and the bound are those of y ~ N(S a, diag s^2)."""
    from bayesart.estimation.crlb import fisher_information
    from bayesart.verification.linear import LinearOperator

    p = 3
    op = LinearOperator(rng.standard_normal((7, 3, p, 2)), rng.standard_normal((9, 3, p, 2)),
                        rng.standard_normal((7, 3, p)), rng.standard_normal((9, 3, p)))
    rows = {"displacement": _random_rows(rng, 7, p, 25, 1.0),
            "velocity": _random_rows(rng, 9, p, 30, 2.0)}
    obs = Observation(op.times, op.displacement_points, op.velocity_points,
                      rows["displacement"], rows["velocity"])
    misfit = GaussianMisfit(op, obs)
    assert misfit.projection is not None  # the linear operator projects the rows too
    ref = {m: r.reference_variance for m, r in rows.items()}
    theta = np.array([0.3, -1.2])
    pred = op.predict(theta)
    direct = 0.0
    for m, r in rows.items():
        res = r.value - r.matrix @ np.asarray(getattr(pred, m)).ravel()
        direct += -0.5 * np.sum(res**2 / r.sigma**2 + np.log(2 * np.pi * r.sigma**2))
    assert misfit.log_likelihood([theta], ref)[0] == pytest.approx(direct, rel=1e-12)
    info = fisher_information(op, theta, ref, observation=obs)
    for m, r in rows.items():
        J = r.matrix @ getattr(op, "Gu" if m == "displacement" else "Gv").reshape(-1, 2)
        np.testing.assert_allclose(info[m], J.T @ (J / r.sigma[:, None] ** 2), rtol=1e-12)


@pytest.mark.slow
def test_the_projected_misfit_of_weighted_rows_equals_the_direct_sum(rom, rng):
    """Beams, sample-volume means, reference times and weights through the projection."""
    p = len(rom.times)
    obs_rows = {m: _random_rows(rng, n, p, 40, 1e-6 if m == "displacement" else 0.1)
                for m, n in (("displacement", rom.n_displacement), ("velocity", rom.n_velocity))}
    obs = Observation(rom.times, rom.displacement_points, rom.velocity_points,
                      obs_rows["displacement"], obs_rows["velocity"])
    misfit = GaussianMisfit(rom, obs)
    assert misfit.projection is not None
    for theta in ([8e6, 2.0], [4e6, 0.5], [1.4e7, 9.0]):
        su, sv = misfit.sum(theta)
        ru, rv = misfit.residuals(theta)
        assert su == pytest.approx(ru @ ru, rel=1e-9) and sv == pytest.approx(rv @ rv, rel=1e-9)
        # and the whitened sums are the sums of (residual / sigma)^2 times sigma_ref^2
        pred = rom.predict(theta)
        raw = obs_rows["velocity"].value - obs_rows["velocity"].matrix @ pred.velocity.ravel()
        ref = obs_rows["velocity"].reference_variance
        assert sv == pytest.approx(ref * np.sum((raw / obs_rows["velocity"].sigma) ** 2),
                                   rel=1e-9)


BAD = {
    "a missing column": (lambda t: t.pop("sigma"), "missing column `sigma`"),
    "an extra column": (lambda t: t.update(depth=t["x"]), "unknown column `depth`"),
    "a point in the wrong unit": (lambda t: [t.update({c: t[c] * 1e-3}) for c in "xyz"],
                                  "multiply them by 1000"),
    "a point outside its subdomain": (lambda t: [t[c].__setitem__(0, 0.2) for c in "xy"],
                                      "lies outside the wall or muscle"),
    "a time outside the pressure record": (lambda t: t["time"].__setitem__(2, 1.5),
                                           "pressure record"),
    "an all-missing modality": (
        lambda t: t["value"].__setitem__(t["modality"] == "velocity", np.nan),
        "every velocity `value` is missing"),
    "an unknown component": (lambda t: t["component"].__setitem__(1, "r"),
                             "`component` must be one of"),
    "a zero beam": (lambda t: [t[c].__setitem__(t["component"] == "beam", 0.0)
                               for c in ("bx", "by", "bz")], "non-zero"),
    "a negative sigma": (lambda t: t["sigma"].__setitem__(4, -1e-7), "`sigma` must be a positive"),
}


@pytest.mark.parametrize("case", list(BAD))
def test_a_bad_table_is_refused_by_name(case, table, tmp_path):
    mutate, message = BAD[case]
    mutate(table)
    t = {k: v.copy() for k, v in table.items()}
    path = tmp_path / "bad.csv"
    if case in ("a missing column", "an extra column"):  # write the CSV by hand
        names = list(t)
        lines = [",".join(names)] + [",".join(str(t[c][i]) for c in names)
                                     for i in range(len(t["modality"]))]
        path.write_text("\n".join(lines) + "\n")
    else:
        write_csv(path, t)
    with pytest.raises(DataFileError) as err:
        load_data(path, SCENE)
    msg = str(err.value)
    assert msg.startswith(str(path)) and message in msg and "\n" not in msg


def test_a_non_numeric_value_names_row_and_column(table, tmp_path):
    path = write_csv(tmp_path / "d.csv", table)
    lines = path.read_text().splitlines()
    cells = lines[3].split(",")
    cells[1] = "noon"
    lines[3] = ",".join(cells)
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(DataFileError, match=r"row 3: `time` must be a number, but is 'noon'"):
        load_data(path, SCENE)


@pytest.mark.parametrize("name, text, message", [
    ("d.npy", b"\x93NUMPY", "unknown data format '.npy'"),
    ("d.npz", b"not a zip", "cannot be read as .npz"),
    ("d.vtu", b"<VTKFile>", "cannot be read as VTK"),
    ("d.vtp", b"<VTKFile>", "cannot be read as VTK point data .* not an XML VTK file"),
    ("d.vtp", b'<VTKFile type="PolyData"><PolyData><Piece><Points><DataArray format="binary">'
              b"AAAA</DataArray></Points></Piece></PolyData></VTKFile>",
     "stored as 'binary'; only ASCII .vtp is read"),
    ("d.csv", b"", "empty file"),
    ("d.csv", b"1,2,3\n4,5,6\n", "the first row must be the header"),
])
def test_a_file_that_is_not_what_it_claims_is_refused(name, text, message, tmp_path):
    path = tmp_path / name
    path.write_bytes(text)
    with pytest.raises(DataFileError, match=message) as err:
        load_data(path, SCENE)
    assert "pickle" not in str(err.value).replace("not read", "")


def test_an_object_array_npz_is_not_unpickled(tmp_path):
    path = tmp_path / "d.npz"
    np.savez(path, modality=np.array([{"a": 1}], dtype=object))
    with pytest.raises(DataFileError, match="Python objects, which are not read"):
        load_data(path, SCENE)


def test_the_run_command_refuses_a_bad_file_in_one_line(table, tmp_path, capsys):
    from bayesart.cli import main

    table["sigma"][0] = -1.0
    path = write_csv(tmp_path / "d.csv", table)
    code = main(["run", str(MODELS / "coronary.toml"), str(MODELS.parent / "inference" /
                                                         "posterior.toml"),
                 "--data", str(path), "--out", str(tmp_path / "out"),
                 *sum((["--set", f"{k}={v}"] for k, v in COARSE.items()), [])])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and "Traceback" not in err
    assert str(path) in err and "`sigma` must be a positive" in err


def test_a_quote_in_the_header_is_refused_in_one_line(table, tmp_path):
    # an unbalanced quote makes the CSV reader take the line break into a column name
    # (found by the property test below): the message escapes it
    path = write_csv(tmp_path / "d.csv", table)
    lines = path.read_text().splitlines()
    lines[0] = lines[0].replace("bx", '"bx', 1)
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(DataFileError, match=r"unknown column `.*\\n") as err:
        load_data(path, SCENE)
    assert "\n" not in str(err.value)


# --- property test: every mutation of a valid file either loads or is refused by name -------

def _mutations():
    cell = st.tuples(st.integers(0, 40), st.integers(0, 11))
    junk = st.sampled_from(["", "nan", "inf", "-1", "0", "x", "beam", "velocity", "1e9",
                            "-0.001", " ", "\"", "1,2", "1e-300"])
    return st.lists(st.one_of(
        st.tuples(st.just("cell"), cell, junk),
        st.tuples(st.just("drop_column"), st.integers(0, 11), st.just("")),
        st.tuples(st.just("rename"), st.integers(0, 11), st.sampled_from(["X", "Value", "t"])),
        st.tuples(st.just("drop_row"), st.integers(1, 40), st.just("")),
        st.tuples(st.just("short_row"), st.integers(1, 40), st.just("")),
    ), min_size=1, max_size=4)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(_mutations())
def test_every_mutated_csv_loads_or_is_refused_by_name(tmp_path, mutations):
    rng = np.random.default_rng(7)
    path = write_csv(tmp_path / "m.csv", valid_table(rng, n_u=2, n_v=2, times=(0.5, 1.0)))
    rows = [ln.split(",") for ln in path.read_text().splitlines()]
    for kind, where, text in mutations:
        if kind == "cell":
            r, c = where
            r = r % len(rows)
            if rows[r]:
                rows[r][c % len(rows[r])] = text
        elif kind == "drop_column":
            for ln in rows:
                if ln:
                    del ln[where % len(ln)]
        elif kind == "rename":
            rows[0][where % len(rows[0])] = text
        elif kind == "drop_row" and len(rows) > 1:
            del rows[1 + (where - 1) % (len(rows) - 1)]
        elif kind == "short_row" and len(rows) > 1:
            rows[1 + (where - 1) % (len(rows) - 1)].pop()
    path.write_text("\n".join(",".join(ln) for ln in rows) + "\n")
    try:
        data = load_data(path, SCENE)
    except DataFileError as exc:
        msg = str(exc)
        assert msg.startswith(str(path)) and "\n" not in msg
    else:
        assert sum(data.n_entries.values()) > 0


def test_a_pressure_trace_of_the_cosine_gives_the_cosine(tmp_path):
    from bayesart.physics.waveform import waveform

    t = np.linspace(0, 1, 201)
    amp = SCENE.values["load"]["pressure_amplitude"]
    path = tmp_path / "p.csv"
    path.write_text("time,pressure\n" + "\n".join(
        f"{float(a)!r},{float(amp * (1.5 - 0.5 * np.cos(2 * np.pi * a)))!r}" for a in t) + "\n")
    traced = SCENE.with_values({"load.pressure_file": str(path)})
    s = np.linspace(0, 1, 37)
    # a periodic cubic spline through 200 intervals: error ~ h^4 w'''' (and h^3, h^2 for
    # its derivatives) with h = 1/200
    for k, tol in ((0, 1e-8), (1, 1e-5), (2, 2e-3)):
        exact = waveform(SCENE, s, k)
        assert np.max(np.abs(waveform(traced, s, k) - exact)) <= tol * np.max(np.abs(exact))


@pytest.mark.parametrize("text, message", [
    ("time,pressure\n0,1\n0.5,2\n", "at least 4 rows"),
    ("time,pressure\n0,1\n0.2,2\n0.1,2\n0.9,1\n", "must increase from 0"),
    ("time,pressure\n0,1\n0.3,-2\n0.6,2\n0.9,1\n", "positive pressures"),
    ("time,pressure\n0,1\n0.3,2\n0.6,2\n1.0,3\n", "must repeat the first"),
])
def test_a_bad_pressure_trace_is_refused_by_name(text, message, tmp_path):
    from bayesart.physics.waveform import read_pressure_trace

    path = tmp_path / "p.csv"
    path.write_text(text)
    with pytest.raises(ValueError, match=message) as err:
        read_pressure_trace(path, 1.0)
    assert "`load.pressure_file`" in str(err.value)


def test_known_noise_without_the_files_sds_is_refused_by_the_plan_key(rng, tmp_path):
    from bayesart.measure.files import load_for_plan

    t = valid_table(rng, n_u=3, n_v=2, times=(0.5, 1.0))
    path = write_csv(tmp_path / "d.csv", dict(t, sigma=np.full(len(t["value"]), np.nan)))
    with pytest.raises(ValueError, match=r"plan key `noise.treatment` = 'known' needs the noise "
                                         r"sds, but .*d.csv gives no `sigma` for the "
                                         r"displacement"):
        load_for_plan(path, SCENE, "known")
    data, scene = load_for_plan(path, SCENE, "marginal")
    assert all(np.isnan(v) for v in data.noise.values())
    assert scene.values["measurements"] != SCENE.values["measurements"]  # the file's points
