"""The console's build at ``/`` and the page a missing build gets (server/console/static.py)."""

from __future__ import annotations

import shutil
from pathlib import Path

from fastapi.testclient import TestClient

from server.app import create_app
from tests.server.conftest import make_settings


def _client(tmp_path: Path, sqlite_template: Path, web_dir: Path) -> TestClient:
    shutil.copy(sqlite_template, tmp_path / "limpact.db")
    settings = make_settings(
        tmp_path / "data", f"sqlite:///{tmp_path / 'limpact.db'}", web_dir=web_dir
    )
    return TestClient(create_app(settings, monitor=False, migrate=False))


def test_build_served_at_root_with_cached_assets(tmp_path: Path, sqlite_template: Path) -> None:
    web = tmp_path / "dist"
    (web / "assets").mkdir(parents=True)
    (web / "index.html").write_text("<!doctype html><title>x</title>console-index")
    (web / "assets" / "index-abc123.js").write_text("console.log(1)")
    client = _client(tmp_path, sqlite_template, web)
    page = client.get("/")
    assert page.status_code == 200
    assert "console-index" in page.text
    assert page.headers["content-type"].startswith("text/html")
    assert "script-src 'self'" in page.headers["content-security-policy"]
    asset = client.get("/assets/index-abc123.js")
    assert asset.status_code == 200
    assert "immutable" in asset.headers["cache-control"]
    assert client.get("/assets/../index.html").status_code == 404
    assert client.get("/assets/missing.js").status_code == 404
    assert "/" not in client.get("/openapi.json").json()["paths"]  # not part of the API


def test_missing_build_explains_how_to_build(tmp_path: Path, sqlite_template: Path) -> None:
    client = _client(tmp_path, sqlite_template, tmp_path / "nowhere")
    page = client.get("/")
    assert page.status_code == 503
    assert "npm ci &amp;&amp; npm run build" in page.text
    assert str(tmp_path / "nowhere") in page.text
    # the API is still there
    assert client.get("/api/v1/health").status_code == 200
