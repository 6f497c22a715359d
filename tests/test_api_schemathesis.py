"""Property-based run of schemathesis against the app's own OpenAPI schema (signed in, on
a live uvicorn server with a real SQLite database): no request may produce a 5xx.

Each API operation is a parametrized case driven by hypothesis through schemathesis'
strategies (its pytest plugin's lazy fixture loader does not run on this pytest).
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
import schemathesis
from _service_support import (
    PASSWORD,
    PATIENT,
    PLAN,
    LiveServer,
    add_users,
    free_port,
    http_login,
    make_settings,
)
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from schemathesis.checks import not_a_server_error

from app.main import create_app

# The schema is the app's own, generated without starting it (the live server serves the
# same document; the test checks that they agree).
_SCHEMA_DOC = create_app(make_settings(Path("/nonexistent"))).openapi()
SCHEMA = schemathesis.openapi.from_dict(_SCHEMA_DOC)
OPERATIONS = [result.ok() for result in SCHEMA.get_all_operations()]
#: Status codes seen per operation (checked at the end: the run got past validation).
SEEN: dict[str, set[int]] = {}


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[LiveServer, dict]]:
    """A live server with users, one patient, one plan and one simulation to find."""
    tmp: Path = tmp_path_factory.mktemp("schemathesis")
    settings_ = make_settings(
        tmp, login_max_attempts=1000, viewer_enabled=True, viewer_port=free_port()
    )
    with LiveServer(settings_) as live:
        add_users(live.app)
        headers = http_login(live.url)
        with httpx.Client(base_url=f"{live.url}/api/v1", headers=headers, timeout=120) as c:
            patient = c.post("/patients/", json=PATIENT).json()
            plan = c.post("/plans/", json=PLAN).json()
            c.post("/simulations/", json={"patient_id": patient["id"], "plan_id": plan["id"]})
            c.post(f"/plans/{plan['id']}/archive")  # deletable (archive before delete)
            # the account operations (reset, deactivate, revoke) target this user, not the
            # admin whose session every other operation shares
            target = c.post("/users/", json={"username": "target", "password": PASSWORD}).json()
        live.app.state.fuzz_user_id = target["id"]
        yield live, headers


def test_served_schema_is_the_tested_one(server):
    live, _ = server
    assert httpx.get(f"{live.url}/api/v1/openapi.json").json() == _SCHEMA_DOC
    assert len(OPERATIONS) >= 20


@pytest.mark.parametrize("operation", OPERATIONS, ids=[op.label for op in OPERATIONS])
def test_no_server_errors(operation, server):
    live, headers = server

    @given(data=st.data())
    @settings(
        max_examples=15,
        deadline=None,
        suppress_health_check=list(HealthCheck),
        derandomize=True,
        database=None,
    )
    def run(data):
        case = data.draw(operation.as_strategy())
        # signing out must not end the session the other operations share
        own = http_login(live.url, "bob") if operation.label.endswith("/logout") else headers
        if "{session_id}" in operation.label:  # never the shared session
            case.path_parameters = {**(case.path_parameters or {}), "session_id": 10**9}
        if "{user_id}" in operation.label:
            case.path_parameters = {
                **(case.path_parameters or {}),
                "user_id": live.app.state.fuzz_user_id,
            }
        if operation.label.endswith("/mirror/live/stream"):
            case.query = {**(case.query or {}), "max_s": 1}  # the feed streams until max_s
        response = case.call(base_url=live.url, headers=own, timeout=120)
        SEEN.setdefault(operation.label, set()).add(response.status_code)
        case.validate_response(response, checks=[not_a_server_error])

    run()


def test_run_reached_the_handlers():
    """Not only 401/422: generated requests were accepted by the handlers too."""
    assert len(SEEN) == len(OPERATIONS), SEEN
    assert 200 in SEEN["GET /api/v1/plans/"]
    successes = [label for label, codes in SEEN.items() if any(c < 300 for c in codes)]
    assert len(successes) >= 10, SEEN
    assert 200 in SEEN["DELETE /api/v1/plans/{plan_id}"]  # the seeded plan was deleted
    assert any(code < 300 for codes in SEEN.values() for code in codes)
    assert all(code < 500 for codes in SEEN.values() for code in codes)
