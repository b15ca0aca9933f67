"""schemathesis against the dashboard's OpenAPI schema: no server error (5xx) on any
endpoint, with the right token (requests get through to validation and the handlers) and
without one (every control request must be refused cleanly)."""

from __future__ import annotations

import secrets
from collections.abc import Iterator
from typing import Any

import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings
from schemathesis.checks import not_a_server_error
from schemathesis.core.result import Ok

from tests.conftest import Procs
from tests.test_dashboard_api import start_dashboard, start_router

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def dash(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[str, str]]:
    procs = Procs(tmp_path_factory.mktemp("dashboard-schema"))
    try:
        endpoint = start_router(procs)
        _, base, _, token = start_dashboard(procs, endpoint, "schema" + secrets.token_hex(3))
        yield base, token
    finally:
        procs.close()


FUZZ = settings(
    max_examples=40,
    deadline=None,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much],
)


def fuzz_every_operation(base: str, headers: dict[str, str], must_refuse: bool) -> list[str]:
    """Run schemathesis' generated cases for each operation; return the operations run.

    (schemathesis' own pytest plugin, ``from_fixture``, does not work with pytest 9 here,
    so each operation's strategy is driven with hypothesis directly.)
    """
    schema = schemathesis.openapi.from_url(base + "/openapi.json")
    labels = []
    for result in schema.get_all_operations():
        assert isinstance(result, Ok), f"schema has an invalid operation: {result}"
        op = result.ok()
        labels.append(op.label)

        @FUZZ
        @given(case=op.as_strategy())
        def check(case: Any) -> None:
            response = case.call(headers=headers)
            case.validate_response(response, checks=[not_a_server_error])
            control = case.path != "/api/info" and case.method.upper() != "GET"
            if must_refuse and control:
                assert response.status_code == 401, (case.method, case.path, response.status_code)

        try:
            check()
        except Exception as exc:
            raise AssertionError(f"{op.label}: {exc}") from exc
    return labels


def test_no_server_error_with_token(dash: tuple[str, str]) -> None:
    labels = fuzz_every_operation(dash[0], {"Authorization": f"Bearer {dash[1]}"}, False)
    assert {
        "POST /api/teleop",
        "DELETE /api/teleop",
        "POST /api/estop",
        "POST /api/estop/clear",
        "POST /api/mission",
        "GET /api/status",
        "GET /api/state",
        "GET /api/info",
    } <= set(labels)


def test_no_server_error_without_token(dash: tuple[str, str]) -> None:
    fuzz_every_operation(dash[0], {"Authorization": "Bearer wrong-token-0123456789"}, True)
