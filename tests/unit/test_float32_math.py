"""The vectorisable float32 exp and log of services/float32_math.py against float64."""
from __future__ import annotations

import numpy as np
from numba import njit

from services.float32_math import exp_neg, log_positive


def _over_array(scalar_function):
    """A compiled loop applying a numba scalar function to each element, as the
    kernels that use it do."""
    @njit(error_model="numpy")
    def apply(values):
        out = np.empty_like(values)
        for x in range(values.shape[0]):
            out[x] = scalar_function(values[x])
        return out
    return apply


_exp_neg = _over_array(exp_neg)
_log_positive = _over_array(log_positive)


def test_negative_exponential_is_exact_to_float32():
    distance = np.linspace(0, 100, 200001).astype(np.float32)
    out = _exp_neg(distance)
    reference = np.exp(-distance.astype(np.float64))
    normal = distance < 87
    assert np.max(np.abs(out[normal] - reference[normal]) / reference[normal]) < 1e-6
    assert np.all(out[~normal] == 0)
    assert out[0] == 1.0


def test_logarithm_is_exact_to_float32_over_the_normal_range():
    # every mantissa region, both sides of sqrt 2, from the smallest normal to the largest float32
    values = np.concatenate([np.geomspace(1.2e-38, 3.4e38, 400001),
                             np.linspace(0.5, 4, 100001)]).astype(np.float32)
    reference = np.log(values.astype(np.float64))
    out = _log_positive(values).astype(np.float64)
    near_one = np.abs(reference) < 1
    assert np.max(np.abs(out - reference)[near_one]) < 1e-6
    assert np.max(np.abs(out - reference)[~near_one] / np.abs(reference[~near_one])) < 2e-7
    assert _log_positive(np.array([1.0], np.float32))[0] == 0.0


def test_logarithm_of_infinity_is_finite():
    out = _log_positive(np.array([np.inf, np.finfo(np.float32).max], np.float32))
    assert np.all(np.isfinite(out)) and abs(out[1] - np.log(np.finfo(np.float32).max)) < 1e-5
