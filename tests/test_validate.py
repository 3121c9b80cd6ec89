"""The shared argument checks (birl._validate) and the exception types callers rely on."""

import math

import numpy as np
import pytest

from birl._validate import InvalidArgument, check_int, check_positive


def test_check_int_accepts_integers_and_returns_python_ints():
    assert check_int("n", 3) == 3
    assert check_int("seed", 0, 0) == 0
    out = check_int("n", np.int64(7))
    assert out == 7 and type(out) is int


@pytest.mark.parametrize("bad", [2.5, 3.0, "3", None, True, np.bool_(True), [1]])
def test_check_int_refuses_other_types_as_type_and_value_errors(bad):
    with pytest.raises(InvalidArgument, match=r"n must be an integer >= 1; got ") as err:
        check_int("n", bad)
    assert isinstance(err.value, TypeError) and isinstance(err.value, ValueError)


def test_check_int_below_the_bound_is_a_value_error_only():
    with pytest.raises(ValueError, match=r"num_chains must be an integer >= 2; got 1") as err:
        check_int("num_chains", np.int32(1), 2)
    assert not isinstance(err.value, TypeError)


def test_check_positive():
    assert check_positive("alpha", 2) == 2.0
    assert check_positive("x", np.float32(0.5)) == 0.5
    assert check_positive("cap", math.inf, allow_inf=True) == math.inf
    for bad in (0, -1.0, math.nan, math.inf):
        with pytest.raises(ValueError, match="must be a positive number") as err:
            check_positive("sigma", bad)
        assert not isinstance(err.value, TypeError)
    for bad in ("1.0", None, False, object()):
        with pytest.raises(TypeError, match="sigma must be a positive number"):
            check_positive("sigma", bad)
