"""Fits as one JAX program: Levenberg-Marquardt as a state machine (identification.fit.lm), and two
units of one structure fitted together, every evaluation of both one vmapped solve, each getting its
own single fit's estimates, standard errors and verdict."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest
from test_identification import PATHS, synthetic_record

import identification.fit.driver
from fcsjax import Rig, RigInputs, RigParams
from fcsjax.physics.params import get, replace
from fcsjax.physics.signals import Chirp, Step, Sum
from identification.fit import Experiment, FitParameter, fit, fit_batch

TS = jnp.linspace(0.0, 0.08, 161)
INPUTS = RigInputs(current=Sum((Step(0.01, 1e-3), Chirp(amplitude=1.5e-3, f0=20.0, f1=300.0, duration=0.05,
                                                        start=0.02))))


def _unit(seed, scale):
    """A rig whose three fitted parameters are ``scale`` times the nominal ones, its noisy record, and
    its fitted parameters from 1.2x its truth within the same bounds as every unit's."""
    nominal = replace(RigParams(), "load.stiffness", 2e6)
    truth = nominal
    for p, k in zip(PATHS, scale):
        truth = replace(truth, p, k * get(nominal, p))
    data, sigma = synthetic_record(seed, truth, TS, INPUTS)
    fps = [FitParameter(p, 1.2 * get(truth, p), 0.2 * get(nominal, p), 5 * get(nominal, p)) for p in PATHS]
    return [Experiment(Rig(), nominal, INPUTS, TS, data, sigma, name="record")], fps, truth


# Two fits through the solver (116 s of a 2-core default run): slow. The default run checks the batch
# path's routing with the fits stood in for (tests/test_fleet_cli.py) and the fit itself elsewhere.
@pytest.mark.slow
def test_two_units_in_one_vmapped_program_get_their_single_fits(monkeypatch):
    units = [_unit(3, (1.0, 1.0, 1.0)), _unit(4, (0.85, 1.3, 1.05))]
    single = [fit(es, fps, max_iterations=40) for es, fps, _ in units]
    rows = []
    real = identification.fit.driver.batched_residual_function

    def counted(*args, **kwargs):
        batch = real(*args, **kwargs)

        def evaluate(U, factors):
            rows.append(int(np.shape(U)[0]))
            return batch(U, factors)

        return evaluate

    monkeypatch.setattr(identification.fit.driver, "batched_residual_function", counted)
    together = fit_batch([es for es, _, _ in units], [fps for _, fps, _ in units], max_iterations=40)
    assert rows and set(rows) == {2}, rows  # every evaluation of the descents: both units at once
    for s, b, (_, _, truth) in zip(single, together, units):
        assert b.status == s.status == "converged", (b.status, b.reason, s.status)
        # the same minimum: the two descents differ only in the last bits of the loosened solves
        assert np.all(np.abs(b.estimates - s.estimates) <= 0.05 * s.std_errors), (b.estimates, s.estimates)
        np.testing.assert_allclose(b.std_errors, s.std_errors, rtol=1e-2)
        assert b.cost_final == pytest.approx(s.cost_final, abs=1e-2)
        for p, x, se in zip(PATHS, b.estimates, b.std_errors):
            assert abs(x - get(truth, p)) <= 4 * se, (p, x, get(truth, p), se)
    assert together[0].estimates[0] != pytest.approx(together[1].estimates[0], rel=0.05)  # two different units


def test_units_of_different_structures_are_refused_as_one_batch():
    (es_a, fps_a, _), (es_b, fps_b, _) = _unit(3, (1.0, 1.0, 1.0)), _unit(4, (1.0, 1.0, 1.0))
    short = [Experiment(Rig(), es_b[0].params, INPUTS, TS[:100], {c: v[:100] for c, v in es_b[0].data.items()},
                        es_b[0].sigma, name="record")]
    with pytest.raises(ValueError, match="differ in structure"):
        fit_batch([es_a, short], [fps_a, fps_b])
    other = [FitParameter(fp.path, fp.initial, fp.lower, 2 * fp.upper) for fp in fps_b]
    with pytest.raises(ValueError, match="differ in paths or bounds"):
        fit_batch([es_a, es_b], [fps_a, other])
