"""Theorem evidence: the exact binomial interval and the fitted constant of P(unsafe) ≤ exp(−c/δ²)."""

import math

import numpy as np
import pytest

from bundlewarp.experiments import reproduce as rp
from bundlewarp.experiments.theorems import NOISE_SCALES, _verdict, clopper_pearson, runs, violation_constant


def test_clopper_pearson_matches_its_closed_forms_and_covers():
    # k = 0 and k = n have closed forms: hi = 1 − (α/2)^(1/n), lo = (α/2)^(1/n)
    for n in (1, 7, 100):
        assert clopper_pearson(0, n)[0] == 0.0
        assert clopper_pearson(0, n)[1] == pytest.approx(1 - 0.025 ** (1 / n), rel=1e-9)
        assert clopper_pearson(n, n)[0] == pytest.approx(0.025 ** (1 / n), rel=1e-9)
    # exact coverage >= 95 % at p = 0.1, n = 40 (sum of binomial probabilities over covering k)
    from scipy.stats import binom

    n, p = 40, 0.1
    cover = sum(binom.pmf(k, n, p) for k in range(n + 1) if clopper_pearson(k, n)[0] <= p <= clopper_pearson(k, n)[1])
    assert cover >= 0.95
    with pytest.raises(ValueError, match="k, n"):
        clopper_pearson(5, 3)


def test_fitted_constant_recovers_c_and_its_interval_covers_it():
    """Trials drawn from P = exp(−c/δ²) exactly: the log fit's c' is close to c on large samples and
    the Bonferroni interval covers c in at least 95 % of seeded repetitions (its guarantee)."""
    c, deltas = 2.0, (1.0, 1.5, 2.0, 3.0)
    probs = [math.exp(-c / d ** 2) for d in deltas]
    rng = np.random.default_rng(0)
    big = violation_constant(deltas, [int(rng.binomial(200_000, p)) for p in probs], [200_000] * 4)
    assert big["slope"] == pytest.approx(c, rel=0.02)
    assert big["c_lo"] <= c <= big["c_hi"] and big["c"] == pytest.approx(c, rel=0.05)
    covered = 0
    for rep in range(200):
        fit = violation_constant(deltas, [int(rng.binomial(300, p)) for p in probs], [300] * 4)
        covered += fit["c_lo"] <= c <= fit["c_hi"]
    assert covered >= 190


def test_no_violations_bound_c_only_from_below_and_a_flat_rate_is_called_out():
    none = violation_constant((1.0, 2.0), [0, 0], [100, 100])
    assert none["c"] == math.inf and none["c_hi"] == math.inf and 0 < none["c_lo"] < math.inf
    assert "no unsafe trial" in _verdict("grid", "mcbf", [0.0, 0.0], none)
    flat = violation_constant((1.0, 2.0, 4.0), [30, 29, 31], [100, 100, 100])
    assert abs(flat["slope"]) < 0.05
    text = _verdict("grid", "mcbf", [0.30, 0.29, 0.31], flat)
    assert "NOT monotone" in text and "unsafe trials already at the smallest" in text
    with pytest.raises(ValueError, match="deltas"):
        violation_constant((0.0,), [1], [2])


def test_theorem_runs_cover_every_level_on_the_cheap_scenes_only():
    plan = rp.Plan(scenes=("grid", "building", "reactor"), seeds=2)
    got = runs(plan)
    assert {(c.scene, c.seed, c.noise_scale) for c in got} == \
        {(s, k, v) for s in ("grid", "reactor") for k in (0, 1) for v in NOISE_SCALES}
    assert all(c.methods == ("mcbf", "cbf") for c in got)
