"""Fixtures for tests of several stations on one PostgreSQL database.

``pg_database`` is a fresh database on the session's PostgreSQL cluster (the throwaway one the
suite starts, or ``LIMPACT_TEST_POSTGRES_URL``); ``installation_key`` is the key all stations of
the installation share; ``stations(n, controllers=k)`` starts ``n`` real ``limpact serve``
processes on that database (the first ``k`` with their simulated controllers) and stops them
all at the end of the test. A start may take a while on a loaded 2-core machine (each server
imports everything and migrates): the bound is ``start_timeout_s``, 240 s unless given.
"""

from __future__ import annotations

import contextlib
import secrets
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from tests.server.conftest import PG, drop_postgres_database, new_postgres_database
from tests.server.live import LiveServer

if PG.kind == "none":
    pytest.skip(f"no PostgreSQL: {PG.reason}", allow_module_level=True)


@pytest.fixture
def pg_database(postgres_server: str) -> Iterator[str]:
    url = new_postgres_database(postgres_server, "stations")
    yield url
    drop_postgres_database(postgres_server, url)


@pytest.fixture
def installation_key() -> str:
    return secrets.token_urlsafe(32)


@pytest.fixture
def stations(
    tmp_path: Path, pg_database: str, installation_key: str
) -> Iterator[Callable[..., list[LiveServer]]]:
    started: list[LiveServer] = []

    def start(
        n: int, controllers: int | None = None, start_timeout_s: float = 240.0, **kw: object
    ) -> list[LiveServer]:
        with_controller = n if controllers is None else controllers
        servers = []
        for i in range(n):
            s = LiveServer(
                tmp_path / f"station{len(started)}",
                database_url=pg_database,
                secret_key=installation_key,
                controller=i < with_controller,
                **kw,  # type: ignore[arg-type]
            )
            started.append(s)
            servers.append(s.start(timeout_s=start_timeout_s))
        return servers

    yield start
    for s in reversed(started):
        with contextlib.suppress(Exception):
            s.stop()
