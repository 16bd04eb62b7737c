"""schemathesis over the whole OpenAPI document, in-process, authenticated as an admin:
no server errors, no responses outside the documented schemas and status codes.

Bounded: a few examples per operation (``MAX_EXAMPLES``), so the test stays within seconds per
database. CI also runs the schemathesis command line against a live server
(tests/server/schemathesis_live.sh).
"""

from __future__ import annotations

import collections
import os
from collections.abc import Iterator
from typing import Any

import pytest
import schemathesis
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from schemathesis.specs.openapi.checks import positive_data_acceptance

from server.app import create_app
from server.core.config import Settings
from tests.server.conftest import FIT, PATIENT, Api
from tests.server.hostile import check_malformed, malformed_bodies

MAX_EXAMPLES = int(os.environ.get("LIMPACT_SCHEMATHESIS_EXAMPLES", "20"))
#: A value can pass the schema and still not fit the device or the patient (an arm too short
#: for the exoskeleton, a support force the spring cannot give): that is a 422 naming the field
#: and why, by design. So "schema-valid data must be accepted" is not checked; every other
#: check is (server errors, status codes, content types, headers, response schemas, negative
#: data rejected, ...).
EXCLUDED = [positive_data_acceptance]


@pytest.fixture
def api_schema(settings: Settings) -> Iterator[Any]:
    app = create_app(settings, monitor=False, migrate=False)
    api = Api(client=None, services=app.state.services)  # type: ignore[arg-type]
    admin = api.user("admin")
    app.state.new_headers = lambda: api.token(admin)  # a fresh token per operation (logout)
    # Real objects, so that half of the generated requests reach them instead of a 404.
    with TestClient(app) as client:
        h = api.token(admin)
        patient = client.post("/api/v1/patients", json=PATIENT, headers=h).json()
        session = client.post(
            "/api/v1/sessions", json={"patient_id": patient["id"]}, headers=h
        ).json()
        client.post(f"/api/v1/sessions/{session['id']}/fit", json=FIT, headers=h)
        cl = client.post(
            f"/api/v1/sessions/{session['id']}/checklists", json={"kind": "don"}, headers=h
        ).json()
    app.state.known_ids = {
        "patient_id": patient["id"],
        "session_id": session["id"],
        "checklist_id": cl["id"],
        # Not the admin whose tokens the run uses: a PATCH may demote or disable its target.
        "user_id": api.user("operator").id,
        "step_key": "low_pressure",
    }
    schema = schemathesis.openapi.from_asgi("/openapi.json", app)
    yield schema
    app.state.services.db.close()


def _fuzz(operation: Any, headers: dict[str, str], known: dict[str, str]) -> set[int]:
    """Run ``MAX_EXAMPLES`` generated cases of one operation; return the status codes seen."""
    codes: set[int] = set()

    @given(case=operation.as_strategy(), use_known=st.booleans())
    @settings(
        max_examples=MAX_EXAMPLES,
        deadline=None,
        suppress_health_check=list(HealthCheck),
        derandomize=True,
        database=None,
    )
    def check(case: schemathesis.Case, use_known: bool) -> None:
        if use_known:
            if case.path_parameters:
                case.path_parameters = {k: known.get(k, v) for k, v in case.path_parameters.items()}
            if case.query and "patient_id" in case.query:
                case.query = {**case.query, "patient_id": known["patient_id"]}
        response = case.call_and_validate(headers=headers, excluded_checks=EXCLUDED)
        codes.add(response.status_code)

    check()
    return codes


def test_the_api_never_errs_and_keeps_to_its_schema(api_schema: Any) -> None:
    failures: list[str] = []
    statuses: dict[str, set[int]] = {}
    operations = [r.ok() for r in api_schema.get_all_operations()]
    # Deleting and closing last, so that the known objects stay usable for the other operations.
    operations.sort(key=lambda op: op.method.upper() == "DELETE" or op.path.endswith("/close"))
    state = api_schema.app.state
    for operation in operations:
        try:
            statuses[operation.label] = _fuzz(operation, state.new_headers(), state.known_ids)
        except (Exception, BaseExceptionGroup) as exc:  # collect every operation's failure
            failures.append(f"{operation.label}: {str(exc)[:1500]}")
    assert len(operations) >= 40
    assert not failures, "\n\n".join(failures)
    # The calls were made and were authenticated: most operations answered 2xx at least once.
    assert len(statuses) == len(operations)
    ok = [label for label, codes in statuses.items() if any(200 <= c < 300 for c in codes)]
    assert len(ok) >= 25, statuses


def test_malformed_bodies_get_a_422_at_their_field(api_schema: Any) -> None:
    """Issue 13, item 6: every operation's example body with one value at a time made NaN,
    Infinity, 1e999, a lone surrogate or an array nested 500/950 levels (what schemathesis,
    generating valid JSON, never sends): a 422 naming the field, never a 500."""
    state = api_schema.app.state
    client = TestClient(api_schema.app)
    headers = {**state.new_headers(), "Content-Type": "application/json"}
    codes: collections.Counter[int] = collections.Counter()
    failures = []
    for method, path, body, field in malformed_bodies(api_schema.app.openapi(), state.known_ids):
        r = client.request(method, path, content=body, headers=headers)
        codes[r.status_code] += 1
        detail = r.json().get("detail") if r.status_code == 422 else None
        problem = check_malformed(r.status_code, detail, field)
        if problem is not None:
            failures.append(f"{method} {path} {body[:60]!r}: {problem}")
    assert sum(codes.values()) > 500, codes
    assert not failures, "\n".join(failures[:40])
