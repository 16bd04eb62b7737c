"""Fixtures of the server tests: a migrated database (SQLite, and PostgreSQL when
``LIMPACT_TEST_POSTGRES_URL`` is set), an app, a TestClient and small factories.

PostgreSQL: one fresh database per test session (``limpact_test_<random>``, migrations
applied), emptied between tests with TRUNCATE; it is dropped at the end. SQLite: one migrated
file per session, copied for every test.
"""

from __future__ import annotations

import os
import secrets
import shutil
import uuid
import warnings
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
from sqlalchemy import create_engine, text
from sqlalchemy.engine import make_url

warnings.filterwarnings("ignore", message=".*httpx2.*")

from fastapi.testclient import TestClient  # noqa: E402

from server.app import create_app  # noqa: E402
from server.core.config import Settings  # noqa: E402
from server.crud import auth as auth_crud  # noqa: E402
from server.crud import users as users_crud  # noqa: E402
from server.db.engine import make_engine  # noqa: E402
from server.db.migrate import upgrade  # noqa: E402
from server.db.models import Base, User  # noqa: E402
from server.services import AppServices  # noqa: E402

PG_URL = os.environ.get("LIMPACT_TEST_POSTGRES_URL")
BACKENDS = ["sqlite"] + (["postgresql"] if PG_URL else [])
ROLES = ("viewer", "operator", "clinician", "admin")
PASSWORD = "test-password-123"
PATIENT: dict[str, Any] = {
    "code": "LMP-0001",
    "birth_year": 1960,
    "sex": "male",
    "body_mass_kg": 75.0,
    "height_m": 1.78,
    "affected_side": "right",
    "diagnosis": "ischaemic stroke",
    "passive_rom_deg": [
        {"min_deg": -5, "max_deg": 100},
        {"min_deg": -25, "max_deg": 85},
        {"min_deg": -50, "max_deg": 55},
        {"min_deg": 2, "max_deg": 130},
    ],
}
FIT: dict[str, Any] = {
    "upper_arm_length_mm": 300,
    "forearm_length_mm": 240,
    "upper_arm_circumference_mm": 100,
    "forearm_circumference_mm": 80,
    "weight_support_fraction": 0.5,
    "elbow_axis_offset_mm": 15,
}


def _pg(url: str) -> str:
    return url.replace("postgresql://", "postgresql+psycopg://", 1)


@pytest.fixture(scope="session")
def sqlite_template(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("template") / "limpact.db"
    engine = make_engine(f"sqlite:///{path}")
    upgrade(engine)
    engine.dispose()
    return path


@pytest.fixture(scope="session")
def postgres_url() -> Iterator[str]:
    assert PG_URL
    admin = create_engine(_pg(PG_URL), isolation_level="AUTOCOMMIT")
    name = f"limpact_test_{secrets.token_hex(4)}"
    with admin.connect() as c:
        c.execute(text(f'CREATE DATABASE "{name}"'))
    url = make_url(_pg(PG_URL)).set(database=name).render_as_string(hide_password=False)
    engine = make_engine(url)
    upgrade(engine)
    engine.dispose()
    yield url
    with admin.connect() as c:
        c.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
    admin.dispose()


def _empty_postgres(url: str) -> None:
    engine = create_engine(url)
    tables = ", ".join(t.name for t in Base.metadata.sorted_tables)
    with engine.begin() as c:
        c.execute(text(f"TRUNCATE {tables} CASCADE"))
        # A test may have disabled the append-only trigger to play an attacker.
        c.execute(text("ALTER TABLE audit_log ENABLE TRIGGER audit_log_append_only"))
        c.execute(
            text("INSERT INTO audit_head (id, last_seq, last_hash) VALUES (1, 0, :h)"),
            {"h": "0" * 64},
        )
    engine.dispose()


@pytest.fixture(params=BACKENDS)
def db_url(request: pytest.FixtureRequest, tmp_path: Path, sqlite_template: Path) -> str:
    if request.param == "sqlite":
        path = tmp_path / "limpact.db"
        shutil.copy(sqlite_template, path)
        return f"sqlite:///{path}"
    url: str = request.getfixturevalue("postgres_url")
    _empty_postgres(url)
    return url


def make_settings(data_dir: Path, db_url: str | None = None, **over: Any) -> Settings:
    """Settings for a test: cheap hashing, generous login limit."""
    values: dict[str, Any] = {
        "data_dir": data_dir,
        "database_url": db_url,
        "argon2_time_cost": 1,
        "argon2_memory_kib": 8,
        "argon2_parallelism": 1,
        "login_failures_per_source": 1000,
        "station": f"t{uuid.uuid4().hex[:12]}",
    }
    values.update(over)
    return Settings(**values)


@pytest.fixture
def settings(tmp_path: Path, db_url: str) -> Settings:
    return make_settings(tmp_path / "data", db_url)


@dataclass
class Api:
    """A TestClient with factories for users, tokens, patients and sessions."""

    client: TestClient
    services: AppServices
    users: dict[str, User] = field(default_factory=dict)

    def user(self, role: str, name: str | None = None) -> User:
        name = name or f"{role}-{uuid.uuid4().hex[:6]}"
        with self.services.db.writer() as s:
            u = users_crud.create_user(
                session=s,
                passwords=self.services.passwords,
                key=self.services.audit_key,
                actor=None,
                username=name,
                role=role,
                password=PASSWORD,
            )
            s.commit()
        return u

    def token(self, user: User) -> dict[str, str]:
        with self.services.db.writer() as s:
            raw, _ = auth_crud.open_auth_session(
                session=s, keys=self.services.keys, user=user, kind="bearer", lifetime_s=3600
            )
            s.commit()
        return {"Authorization": f"Bearer {raw}"}

    def as_role(self, role: str) -> dict[str, str]:
        """Headers of a (cached) user of ``role``."""
        if role not in self.users:
            self.users[role] = self.user(role)
        return self.token(self.users[role])

    def patient(self, **over: Any) -> dict[str, Any]:
        body = {**PATIENT, "code": f"P-{uuid.uuid4().hex[:8]}", **over}
        r = self.client.post("/api/v1/patients", json=body, headers=self.as_role("clinician"))
        assert r.status_code == 201, r.text
        return r.json()

    def session(self, patient_id: str | None = None) -> dict[str, Any]:
        pid = patient_id or self.patient()["id"]
        r = self.client.post(
            "/api/v1/sessions", json={"patient_id": pid}, headers=self.as_role("operator")
        )
        assert r.status_code == 201, r.text
        return r.json()

    def audit_actions(self) -> list[str]:
        r = self.client.get("/api/v1/audit?limit=500", headers=self.as_role("admin"))
        assert r.status_code == 200, r.text
        return [e["action"] for e in r.json()["data"]]


@pytest.fixture
def api(settings: Settings) -> Iterator[Api]:
    app = create_app(settings, monitor=False, migrate=False)
    with TestClient(app) as client:
        yield Api(client=client, services=app.state.services)
    app.state.services.db.close()
