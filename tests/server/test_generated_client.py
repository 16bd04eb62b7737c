"""A client generated from the OpenAPI document with ``openapi-python-client`` (issue 14).

The document must declare every answer's body, or the generator leaves it out or cannot type
it: the two zip downloads (a binary schema), every 422 (the app's error body, whose items carry
``field``), the 201 of ``PUT /protocols/{id}``. The generator is run on the app's document into
a temporary directory with the configuration a client needs
(tests/server/openapi-python-client.yml: the zip read as bytes) and must print no warning;
the package it wrote is then imported and runs a session against a real ``limpact serve``
with its simulated controller: log in, a patient, a session, the fit (a 422 first, typed),
the don checklist, a protocol validated and dry-run, a short trial to its end, the protocol
edited after it ran (201, a new version), the session's bundle and the database export
downloaded as zips.
"""

from __future__ import annotations

import importlib
import io
import json
import os
import shutil
import subprocess
import sys
import time
import uuid
import zipfile
from collections.abc import Iterator
from pathlib import Path
from types import ModuleType
from typing import Any

import pytest

from server.app import create_app
from tests.server.conftest import make_settings
from tests.server.live import FIT, PATIENT, LiveServer, prbs_protocol

CONFIG = Path(__file__).with_name("openapi-python-client.yml")
PACKAGE = "limpact_generated_client"
BIN = Path(sys.executable).parent
GENERATOR = BIN / "openapi-python-client"
ERRORS = {"$ref": "#/components/schemas/HTTPValidationError"}


@pytest.fixture(scope="module")
def document(tmp_path_factory: pytest.TempPathFactory, sqlite_template: Path) -> dict[str, Any]:
    data = tmp_path_factory.mktemp("openapi-doc")
    shutil.copy(sqlite_template, data / "limpact.db")
    app = create_app(
        make_settings(data / "data", f"sqlite:///{data / 'limpact.db'}"),
        monitor=False,
        migrate=False,
    )
    try:
        return app.openapi()
    finally:
        app.state.services.db.close()


@pytest.fixture(scope="module")
def generated(
    tmp_path_factory: pytest.TempPathFactory, document: dict[str, Any]
) -> tuple[Path, subprocess.CompletedProcess[str]]:
    """The generator run on the document: the directory holding the package, and the run."""
    work = tmp_path_factory.mktemp("client")
    spec = work / "openapi.json"
    spec.write_text(json.dumps(document))
    # The generator formats its output with ruff (its post hooks): ruff must be on the PATH.
    env = {**os.environ, "PATH": f"{BIN}{os.pathsep}{os.environ.get('PATH', '')}"}
    run = subprocess.run(
        [str(GENERATOR), "generate", "--path", str(spec), "--output-path", str(work / PACKAGE),
         "--meta", "none", "--config", str(CONFIG)],
        capture_output=True, text=True, env=env, cwd=work, timeout=300,
    )  # fmt: skip
    return work, run


@pytest.fixture(scope="module")
def client_package(
    generated: tuple[Path, subprocess.CompletedProcess[str]],
) -> Iterator[ModuleType]:
    work, run = generated
    assert run.returncode == 0, run.stdout + run.stderr
    sys.path.insert(0, str(work))
    try:
        yield importlib.import_module(PACKAGE)
    finally:
        sys.path.remove(str(work))
        for name in [n for n in sys.modules if n == PACKAGE or n.startswith(PACKAGE + ".")]:
            del sys.modules[name]


def _resolve(doc: dict[str, Any], node: dict[str, Any]) -> dict[str, Any]:
    while "$ref" in node:
        for part in node["$ref"].removeprefix("#/").split("/"):
            doc = doc[part]
        node = doc
    return node


def test_every_answer_declares_its_body(document: dict[str, Any]) -> None:
    """Every response but a 204 has a body with a schema; every 422 is the app's error body."""
    problems = []
    for path, item in document["paths"].items():
        for method, op in item.items():
            for code, resp in op["responses"].items():
                label = f"{method.upper()} {path} {code}"
                content = resp.get("content") or {}
                if code == "204":
                    if content:
                        problems.append(f"{label}: a 204 has no body")
                    continue
                if not content:
                    problems.append(f"{label}: no body declared")
                for media_type, media in content.items():
                    if not media.get("schema"):
                        problems.append(f"{label} ({media_type}): no schema")
                if code == "422" and content != {"application/json": {"schema": ERRORS}}:
                    problems.append(f"{label}: not the app's HTTPValidationError")
            if ("parameters" in op or "requestBody" in op) and "422" not in op["responses"]:
                problems.append(f"{method.upper()} {path}: takes input but lists no 422")
    assert not problems, "\n".join(problems)
    item = document["components"]["schemas"]["ValidationError"]
    assert {"loc", "msg", "type", "field"} <= set(item["required"])
    assert item["properties"]["field"]["type"] == "string"
    zips = [
        document["paths"]["/api/v1/sessions/{session_id}/export"]["post"],
        document["paths"]["/api/v1/exports/database"]["post"],
    ]
    for op in zips:
        assert op["responses"]["200"]["content"] == {
            "application/zip": {"schema": {"type": "string", "format": "binary"}}
        }
    put = document["paths"]["/api/v1/protocols/{protocol_id}"]["put"]["responses"]
    for code in ("200", "201"):
        schema = put[code]["content"]["application/json"]["schema"]
        assert _resolve(document, schema)["title"] == "ProtocolPublic"


def test_the_generator_warns_of_nothing(
    generated: tuple[Path, subprocess.CompletedProcess[str]],
) -> None:
    work, run = generated
    output = run.stdout + run.stderr
    assert run.returncode == 0, output
    lowered = output.lower()
    for word in ("warning", "cannot parse", "unsupported", "omitted", "not in path", "error"):
        assert word not in lowered, output
    # Everything the session below needs was written, the downloads included.
    api = work / PACKAGE / "api"
    assert (api / "trials" / "export_session_api_v1_sessions_session_id_export_post.py").is_file()
    assert (api / "trials" / "export_database_api_v1_exports_database_post.py").is_file()
    assert (work / PACKAGE / "models" / "http_validation_error.py").is_file()


def _op(pkg: ModuleType, endpoint: str) -> Any:
    """The generated module of the operation whose endpoint function is ``endpoint`` (the
    generator names it after the operation id, ``<endpoint>_api_v1_<path>_<method>``)."""
    root = Path(pkg.__file__ or "").parent
    found = sorted(root.glob(f"api/*/{endpoint}_api_v1_*.py"))
    assert len(found) == 1, (endpoint, found)
    tag, name = found[0].parent.name, found[0].stem
    return importlib.import_module(f"{pkg.__name__}.api.{tag}.{name}")


def _models(pkg: ModuleType) -> Any:
    return importlib.import_module(f"{pkg.__name__}.models")


def _wait(what: str, timeout_s: float, cond: Any) -> Any:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        got = cond()
        if got:
            return got
        time.sleep(0.1)
    raise TimeoutError(f"timed out after {timeout_s:g} s waiting for {what}")


def _is_zip(payload: bytes) -> zipfile.ZipFile:
    assert payload[:4] == b"PK\x03\x04", payload[:40]
    archive = zipfile.ZipFile(io.BytesIO(payload))
    assert archive.testzip() is None
    return archive


def test_a_generated_client_runs_a_session(tmp_path: Path, client_package: ModuleType) -> None:
    pkg = client_package
    m = _models(pkg)
    types = importlib.import_module(f"{pkg.__name__}.types")
    srv = LiveServer(
        tmp_path, station=f"gen{uuid.uuid4().hex[:8]}", overrun_streak=1000, heartbeat_timeout_s=0.3
    ).start()
    try:
        root = srv.base.removesuffix("/api/v1")
        anonymous = pkg.Client(base_url=root, raise_on_unexpected_status=True, timeout=None)
        ready = _op(pkg, "ready")
        _wait(
            "GET /api/v1/health/ready",
            60.0,
            lambda: ready.sync_detailed(client=anonymous).status_code == 200,
        )

        token = _op(pkg, "token").sync(
            client=anonymous, body=m.TokenForm(username="live", password=srv.password)
        )
        assert isinstance(token, m.Token), token
        client = pkg.AuthenticatedClient(
            base_url=root, token=token.access_token, raise_on_unexpected_status=True,
            timeout=None,
        )  # fmt: skip
        me = _op(pkg, "me").sync(client=client)
        assert isinstance(me, m.UserPublic) and me.username == "live"

        code = f"GEN-{uuid.uuid4().hex[:6].upper()}"
        patient = _op(pkg, "create_patient").sync(
            client=client, body=m.PatientCreate.from_dict({**PATIENT, "code": code})
        )
        assert isinstance(patient, m.PatientPublic), patient
        session = _op(pkg, "create_session").sync(
            client=client, body=m.SessionCreate(patient_id=uuid.UUID(patient.id))
        )
        assert isinstance(session, m.SessionPublic), session
        sid = uuid.UUID(session.id)

        record_fit = _op(pkg, "record_fit")
        # A bad value: the 422 is typed, its item names the field.
        bad = record_fit.sync_detailed(
            sid, client=client, body=m.FitCreate.from_dict({**FIT, "upper_arm_length_mm": 5})
        )
        assert bad.status_code == 422 and isinstance(bad.parsed, m.HTTPValidationError)
        assert [e.field for e in bad.parsed.detail] == ["body.upper_arm_length_mm"], bad.content
        fit = record_fit.sync(sid, client=client, body=m.FitCreate.from_dict(FIT))
        assert isinstance(fit, m.FitPublic), fit

        checklist = _op(pkg, "start_checklist").sync(
            sid, client=client, body=m.ChecklistCreate(kind=m.ChecklistCreateKind.DON)
        )
        assert isinstance(checklist, m.ChecklistPublic), checklist
        confirm = _op(pkg, "confirm_step")
        for step in checklist.steps:
            done = confirm.sync(
                sid, uuid.UUID(checklist.id), step.key, client=client, body=m.StepConfirm()
            )
            assert isinstance(done, m.ChecklistPublic), done
        readiness = _op(pkg, "get_readiness")
        state = readiness.sync(sid, client=client)
        assert isinstance(state, m.Readiness) and state.ready, state

        body = m.ProtocolBody.from_dict(prbs_protocol("generated client PRBS", 3.0))
        protocol = _op(pkg, "create_protocol").sync(client=client, body=body)
        assert isinstance(protocol, m.ProtocolPublic), protocol
        pid = uuid.UUID(protocol.id)
        valid = _op(pkg, "validate_protocol").sync(client=client, body=body, session_id=sid)
        assert isinstance(valid, m.ValidationPublic) and valid.valid, valid
        dry = _op(pkg, "dry_run_protocol").sync(
            pid, client=client, body=m.DryRunRequest(session_id=sid)
        )
        assert isinstance(dry, m.DryRunPublic) and not dry.would_trip, dry

        trial = _op(pkg, "start_trial").sync(
            sid, client=client, body=m.TrialCreate(protocol_id=pid)
        )
        assert isinstance(trial, m.TrialPublic), trial
        progress = _op(pkg, "trial_progress")
        tid = uuid.UUID(trial.id)

        def ended() -> Any:
            p = progress.sync(tid, client=client)
            assert isinstance(p, m.TrialProgress), p
            return p if p.status != m.TrialProgressStatus.RUNNING else None

        _wait("the trial's end", 60.0, ended)
        done_trial = _op(pkg, "get_trial").sync(tid, client=client)
        assert isinstance(done_trial, m.TrialPublic)
        assert done_trial.status == m.TrialPublicStatus.COMPLETED, done_trial.reason

        # The protocol has run: an edit is a new version, a 201 with the version's body.
        edited = m.ProtocolBody.from_dict(
            {**prbs_protocol("generated client PRBS", 3.0), "description": "edited after a run"}
        )
        put = _op(pkg, "update_protocol")
        answer = put.sync_detailed(pid, client=client, body=edited)
        assert answer.status_code == 201, answer.content
        assert isinstance(answer.parsed, m.ProtocolPublic) and answer.parsed.version == 2

        export = _op(pkg, "export_session")
        bundle = export.sync_detailed(sid, client=client, body=m.ExportRequest(csv=False))
        assert bundle.status_code == 200 and isinstance(bundle.parsed, types.File)
        names = _is_zip(bundle.parsed.payload.read()).namelist()
        assert any(n.endswith("MANIFEST.sha256") for n in names), names
        assert any(n.endswith("_motion.tsv") for n in names), names

        database = _op(pkg, "export_database")
        archive = database.sync_detailed(
            client=client, body=m.DatabaseExportRequest(patient_codes=[code])
        )
        assert archive.status_code == 200 and isinstance(archive.parsed, types.File)
        _is_zip(archive.parsed.payload.read())
        unknown = database.sync_detailed(
            client=client, body=m.DatabaseExportRequest(patient_codes=["NO-SUCH-CODE"])
        )
        assert unknown.status_code == 422 and isinstance(unknown.parsed, m.HTTPValidationError)
        assert unknown.parsed.detail[0].field == "body.patient_codes", unknown.content
    finally:
        srv.stop()
