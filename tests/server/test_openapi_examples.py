"""Every request body in the OpenAPI document carries an example, and every example is valid.

The check walks ``app.openapi()``: an operation with a ``requestBody`` must show an example,
either on the media type (``example``, or ``examples`` from ``openapi_examples=``) or on the
body's schema (``examples`` in ``json_schema_extra``). Each example is then validated against
the route's own body model (found through the route's ``body_field``), the way FastAPI
validates a request, so an example can never drift from the schema. Routes added later are
covered without touching this file; a failure names the method and the path.
"""

from __future__ import annotations

import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import Annotated, Any

import fastapi.routing
import pytest
from fastapi import Body, FastAPI, Form
from fastapi.routing import APIRoute
from pydantic import BaseModel, ConfigDict, Field, TypeAdapter, ValidationError

from server.app import create_app
from server.db.models import TrialStatus
from tests.server.conftest import make_settings

JSON = "application/json"
URLENCODED = "application/x-www-form-urlencoded"
#: Operations with a body in the app today; the walk must find at least these many.
KNOWN_BODY_OPERATIONS = 18


def body_annotations(app: FastAPI) -> dict[tuple[str, str], Any]:
    """``(METHOD, path)`` -> the type FastAPI validates the body with, for every documented
    route that takes a body."""
    # FastAPI >= 0.16x keeps included routers as branches; iter_route_contexts flattens them
    # (and is what its own OpenAPI generator walks). Older versions list the routes flat.
    iterate = getattr(fastapi.routing, "iter_route_contexts", None)
    contexts: list[Any] = list(iterate(app.routes)) if iterate else list(app.routes)
    found: dict[tuple[str, str], Any] = {}
    for ctx in contexts:
        route = getattr(ctx, "original_route", ctx)
        if not isinstance(route, APIRoute) or not ctx.include_in_schema:
            continue
        if ctx.body_field is None:
            continue
        for method in ctx.methods:
            found[(method.upper(), ctx.path_format)] = ctx.body_field.field_info.annotation
    return found


def _resolve(doc: dict[str, Any], schema: dict[str, Any]) -> dict[str, Any]:
    while "$ref" in schema:
        ref = schema["$ref"]
        assert ref.startswith("#/"), f"only local references are expected, got {ref}"
        node: Any = doc
        for part in ref[2:].split("/"):
            node = node[part]
        schema = node
    return schema


def _examples(doc: dict[str, Any], media: dict[str, Any]) -> tuple[list[Any], list[str]]:
    """The example values shown for one media type, and what is wrong with them."""
    values: list[Any] = []
    wrong: list[str] = []
    if "example" in media:
        values.append(media["example"])
    for name, example in (media.get("examples") or {}).items():
        if "value" in example:
            values.append(example["value"])
        else:  # externalValue: nothing here to validate
            wrong.append(f"example {name!r} has no inline 'value'")
    schema = _resolve(doc, media.get("schema") or {})
    values.extend(schema.get("examples") or [])
    if "example" in schema:
        values.append(schema["example"])
    return values, wrong


def _form_text(value: Any) -> Any:
    """An example as a url-encoded form carries it: text (the way httpx encodes values)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, list):
        return [_form_text(v) for v in value]
    return str(value)


def _validate(annotation: Any, value: Any) -> str | None:
    """None if ``value`` is a valid body, else the errors (field: message)."""
    try:
        if isinstance(annotation, type) and issubclass(annotation, BaseModel):
            annotation.model_validate(value)
        else:
            TypeAdapter(annotation).validate_python(value)
    except ValidationError as exc:
        return "; ".join(
            f"{'.'.join(str(p) for p in e['loc']) or '(body)'}: {e['msg']}" for e in exc.errors()
        )
    return None


def example_problems(app: FastAPI) -> tuple[list[str], int]:
    """What is missing or wrong in the request-body examples of ``app``, one line per problem
    naming the method and path; and how many operations take a body."""
    doc = app.openapi()
    bodies = body_annotations(app)
    problems: list[str] = []
    operations = 0
    for path, item in doc.get("paths", {}).items():
        for method, operation in item.items():
            if not isinstance(operation, dict) or "requestBody" not in operation:
                continue
            operations += 1
            label = f"{method.upper()} {path}"
            annotation = bodies.get((method.upper(), path))
            if annotation is None:
                problems.append(f"{label}: has a requestBody but no route body model was found")
            body = _resolve(doc, operation["requestBody"])
            for media_type, media in (body.get("content") or {}).items():
                values, wrong = _examples(doc, media)
                problems += [f"{label} ({media_type}): {w}" for w in wrong]
                if not values:
                    problems.append(
                        f"{label} ({media_type}): the request body has no example; add "
                        "json_schema_extra={'examples': [...]} to the body model's model_config "
                        "or openapi_examples= to its Body()/Form() parameter"
                    )
                    continue
                if annotation is None:
                    continue
                if media_type == JSON or media_type.endswith("+json"):
                    sent = values
                elif media_type == URLENCODED:
                    if not all(isinstance(v, dict) for v in values):
                        problems.append(f"{label} ({media_type}): a form example must be an object")
                        continue
                    sent = [
                        {k: _form_text(v) for k, v in value.items() if v is not None}
                        for value in values
                    ]
                else:  # multipart (files): an example is all that can be asked here
                    continue
                for i, value in enumerate(sent):
                    error = _validate(annotation, value)
                    if error:
                        problems.append(
                            f"{label} ({media_type}): example {i} is not a valid body: {error}"
                        )
    documented = {
        (m.upper(), p)
        for p, item in doc.get("paths", {}).items()
        for m, op in item.items()
        if isinstance(op, dict) and "requestBody" in op
    }
    for method, path in sorted(set(bodies) - documented):
        problems.append(f"{method} {path}: takes a body that the OpenAPI document does not show")
    return problems, operations


@pytest.fixture(scope="module")
def app(tmp_path_factory: pytest.TempPathFactory, sqlite_template: Path) -> Iterator[FastAPI]:
    data = tmp_path_factory.mktemp("openapi")
    shutil.copy(sqlite_template, data / "limpact.db")
    built = create_app(
        make_settings(data / "data", f"sqlite:///{data / 'limpact.db'}"),
        monitor=False,
        migrate=False,
    )
    yield built
    built.state.services.db.close()


def test_every_request_body_has_a_valid_example(app: FastAPI) -> None:
    problems, operations = example_problems(app)
    assert not problems, "\n".join(problems)
    # The walk saw the bodies (a walk that finds nothing would pass vacuously).
    assert operations >= KNOWN_BODY_OPERATIONS
    assert len(body_annotations(app)) == operations


def test_the_form_login_shows_its_example(app: FastAPI) -> None:
    body = app.openapi()["paths"]["/api/v1/auth/token"]["post"]["requestBody"]
    values, _ = _examples(app.openapi(), body["content"][URLENCODED])
    assert values and values[0]["grant_type"] == "password"


# The checker itself: it must fail where it should, naming the method and path.


class _Segment(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)
    length_mm: float = Field(ge=10, le=600)


class _SegmentWithExample(_Segment):
    model_config = ConfigDict(json_schema_extra={"examples": [{"length_mm": 305}]})


class _SegmentWithBadExample(_Segment):
    model_config = ConfigDict(json_schema_extra={"examples": [{"length_mm": -5}]})


def _toy_app() -> FastAPI:
    toy = FastAPI()

    @toy.post("/bare")
    def bare(body: _Segment) -> None: ...

    @toy.put("/drifted/{item_id}")
    def drifted(item_id: int, body: _SegmentWithBadExample) -> None: ...

    @toy.post("/good")
    def good(body: _SegmentWithExample) -> None: ...

    @toy.patch("/inline")
    def inline(
        body: Annotated[
            _Segment,
            Body(openapi_examples={"short": {"summary": "short arm", "value": {"length_mm": 270}}}),
        ],
    ) -> None: ...

    @toy.patch("/inline-bad")
    def inline_bad(
        body: Annotated[_Segment, Body(openapi_examples={"zero": {"value": {"length_mm": 0}}})],
    ) -> None: ...

    @toy.post("/form")
    def form(
        name: Annotated[str, Form(min_length=3, examples=["o.jansen"])],
        length_mm: Annotated[float, Form(ge=10)],
    ) -> None: ...

    return toy


def test_the_checker_names_each_missing_or_invalid_example() -> None:
    problems, operations = example_problems(_toy_app())
    assert operations == 6
    text = "\n".join(problems)
    assert any(
        p.startswith("POST /bare (application/json): the request body has no example")
        for p in problems
    ), text
    assert any(
        p.startswith("PUT /drifted/{item_id} (application/json): example 0 is not a valid body")
        and "length_mm" in p
        for p in problems
    ), text
    assert any(p.startswith("PATCH /inline-bad (application/json): example 0") for p in problems), (
        text
    )
    # Field-level examples of a form do not make an example of the body.
    assert any(
        p.startswith(f"POST /form ({URLENCODED}): the request body has no example")
        for p in problems
    ), text
    for fine in ("POST /good ", "PATCH /inline "):
        assert not any(p.startswith(fine) for p in problems), text
    assert len(problems) == 4, text


class _StrictLogin(BaseModel):
    model_config = ConfigDict(
        strict=True, json_schema_extra={"examples": [{"username": "admin", "attempt": 3}]}
    )
    username: str
    attempt: int


def test_a_form_example_is_validated_as_the_text_a_form_carries() -> None:
    toy = FastAPI()

    @toy.post("/login")
    def login(form: Annotated[_StrictLogin, Form()]) -> None: ...

    problems, _ = example_problems(toy)
    # A strict int field cannot take the text "3" that the form sends.
    assert len(problems) == 1 and problems[0].startswith(f"POST /login ({URLENCODED}): example 0")
    assert "attempt" in problems[0]


def test_the_trial_status_fields_list_the_words_of_trial_status_inline(app: FastAPI) -> None:
    # TrialStatus (server/db/models.py) is the one spelling of a trial's status; on the wire the
    # words stay an inline enum of a string field, as before it existed.
    schemas = app.openapi()["components"]["schemas"]
    words = [s.value for s in TrialStatus]
    ended = ["completed", "aborted", "tripped", "failed", "interrupted"]
    assert words == ["starting", "running", *ended]
    for model in ("TrialPublic", "TrialProgress"):
        status = schemas[model]["properties"]["status"]
        assert status == {"enum": words, "title": "Status", "type": "string"}, model
    assert "TrialStatus" not in schemas
    assert TrialStatus.RUNNING == "running" and f"trial.{TrialStatus.TRIPPED}" == "trial.tripped"
