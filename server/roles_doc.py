"""The role x route matrix of docs/api-roles.md, generated from the OpenAPI document.

``python -m server.roles_doc > docs/api-roles.md`` rewrites the file; a test checks that
the file is what this module generates and walks the same matrix against the live app.
"""

from __future__ import annotations

from typing import Any

from server.core.roles import ROLE_NAMES

__all__ = ["ROLE_ORDER", "operations", "render"]

ROLE_ORDER = ("none", *ROLE_NAMES)
_METHODS = ("get", "post", "put", "patch", "delete")

_HEADER = """# API roles: who may call what

Generated from the OpenAPI document by `server/roles_doc.py`
(`python -m server.roles_doc > docs/api-roles.md`); `tests/server/test_roles.py` checks that
this file is current and calls every route with every role. Roles include the ones before them:
viewer < operator < clinician < admin.

- **ok**: allowed (the answer may still be 404, 409, 422 or 503 for that request).
- **401**: refused without a login (no token or cookie, or an expired/revoked one).
- **403**: refused, the role is too low.
- Login and health need no login. State-changing requests made with the browser cookie also
  need the `X-CSRF-Token` header and must come from the server's own origin (403 with
  `Sec-Fetch-Site: cross-site`/`same-site` or a foreign `Origin`; no `Origin` at all passes);
  bearer-token requests need neither. The login routes refuse a foreign origin too. The
  e-stop needs the CSRF token but is never refused for its origin.
- **429** (login routes only): too many failed logins; `Retry-After` says when to try again.
  The throttle is per (account, address) with growing delays, per known browser, and capped per
  address and per account (docs/server.md, "Login throttling"); no account is ever locked.
- Every answer carries the security headers (CSP, nosniff, frame-ancestors/X-Frame-Options,
  Referrer-Policy, `Cache-Control: no-store`; docs/server.md, "Security headers").
- Skipping a checklist step needs the clinician role; confirming one, the operator role.

"""


def operations(openapi: dict[str, Any]) -> list[tuple[str, str, str, str]]:
    """``(method, path, required role, summary)`` of every operation, in path order."""
    out = []
    for path, item in sorted(openapi["paths"].items()):
        for method in _METHODS:
            op = item.get(method)
            if op is not None:
                out.append(
                    (method.upper(), path, op.get("x-required-role", "?"), op.get("summary", ""))
                )
    return out


def _cell(required: str, caller: str) -> str:
    if required == "none":
        return "ok"
    if caller == "none":
        return "401"
    return "ok" if ROLE_ORDER.index(caller) >= ROLE_ORDER.index(required) else "403"


def render(openapi: dict[str, Any]) -> str:
    """The whole of docs/api-roles.md."""
    lines = [_HEADER.rstrip("\n"), ""]
    lines.append("| method | path | lowest role | " + " | ".join(ROLE_ORDER) + " | what |")
    lines.append("|---|---|---|" + "---|" * len(ROLE_ORDER) + "---|")
    for method, path, required, summary in operations(openapi):
        cells = " | ".join(_cell(required, c) for c in ROLE_ORDER)
        lines.append(f"| {method} | `{path}` | {required} | {cells} | {summary} |")
    return "\n".join(lines) + "\n"


def _main() -> int:
    import sys
    import tempfile
    from pathlib import Path

    from server.app import create_app
    from server.core.config import Settings

    with tempfile.TemporaryDirectory() as d:
        app = create_app(Settings(data_dir=Path(d), database_url=None), monitor=False)
        sys.stdout.write(render(app.openapi()))
        app.state.services.db.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(_main())
