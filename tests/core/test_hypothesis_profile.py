"""The Hypothesis profile that tests/conftest.py loads for CI: derandomized, so a failure reproduces."""

import os

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st


def _draws() -> list:
    seen = []

    @given(st.floats(-1e3, 1e3), st.integers(-(10**6), 10**6))
    def draw(x, n):
        seen.append((x, n))

    draw()
    return seen


def test_ci_profile_draws_the_same_examples_on_every_run():
    if os.environ.get("HYPOTHESIS_PROFILE", "ci") != "ci":
        pytest.skip("HYPOTHESIS_PROFILE chose another profile")
    assert settings.default.derandomize and settings.default.database is None and settings.default.deadline is None
    first, second = _draws(), _draws()
    assert first == second and len(set(first)) > 10
