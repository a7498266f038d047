"""Flow tests run against Prefect's test harness (tests/conftest.py), started once per session."""

import pytest


@pytest.fixture(scope="session", autouse=True)
def _harness_for_every_flow_test(prefect_harness):
    yield
