"""Every fused backend agrees with the reference on hypothesis-drawn inputs."""

import pytest
import torch
from hypothesis import HealthCheck, given, settings

from .conftest import FUSED
from .helpers import assert_matches_reference
from .strategies import op_cases

SETTINGS = settings(max_examples=40, deadline=None,
                    suppress_health_check=[HealthCheck.function_scoped_fixture])


@pytest.mark.parametrize("backend, device", FUSED)
@SETTINGS
@given(case=op_cases())
def test_float64_matches_reference(backend, device, case):
    assert_matches_reference(backend, device, case, torch.float64, tol=1e-12)


@pytest.mark.parametrize("backend, device", FUSED)
@SETTINGS
@given(case=op_cases())
def test_float32_matches_reference(backend, device, case):
    assert_matches_reference(backend, device, case, torch.float32, tol=2e-5)
