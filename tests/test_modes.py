"""Modes of a posterior sample: their number and masses against known mixtures."""

import numpy as np
import pytest

from bayesart.posterior.modes import find_modes


def test_two_separated_modes_and_their_masses(rng):
    n = 6000
    first = rng.random(n) < 0.3
    X = np.where(first[:, None], rng.normal([-2.0, 1.0], 0.2, (n, 2)),
                 rng.normal([2.0, 1.0], [0.3, 0.1], (n, 2)))
    lp = -0.5 * np.sum(X**2, axis=1)
    modes = find_modes(X, lp, ("phi0", "z0"))
    assert len(modes) == 2
    assert modes[0].mass == pytest.approx(0.7, abs=0.03)
    assert modes[1].mass == pytest.approx(0.3, abs=0.03)
    assert modes[0].mean["phi0"] == pytest.approx(2.0, abs=0.03)
    assert modes[1].mean["phi0"] == pytest.approx(-2.0, abs=0.03)
    assert modes[0].sd["z0"] == pytest.approx(0.1, rel=0.1)


def test_one_curved_mode_stays_one(rng):
    """A banana (the G_s-alpha ridge's shape) is one mode, however curved."""
    t = rng.normal(0, 1, 5000)
    X = np.column_stack([t, t**2 + 0.1 * rng.standard_normal(5000)])
    modes = find_modes(X, -t**2, ("a", "b"))
    assert len(modes) == 1 and modes[0].mass > 0.99


def test_bad_input_is_named():
    with pytest.raises(ValueError, match=r"`draws` must have shape \(n >= 10, 2\)"):
        find_modes(np.zeros((5, 2)), np.zeros(5), ("a", "b"))
