#!/usr/bin/env bash
# schemathesis against a live `limpact serve` on loopback, authenticated with a bearer token.
#
# Used by .ci/run after the test suite: starts the server without a controller in a temporary
# data directory, makes an admin account, gets a token from POST /api/v1/auth/token and runs
# `schemathesis run` over the whole OpenAPI document. Fails on any server error or schema
# violation. The check "schema-valid data is accepted" is left out: a value can pass the schema
# and still not fit the device (a 422 that names the field and why, by design). Logout is left
# out too: it would revoke the token the rest of the run uses. Before it, the bodies that
# schemathesis, generating valid JSON, never sends (issue 13, item 6): every operation's
# example with one value at a time made NaN, Infinity, 1e999, a lone surrogate or an array
# nested 500/950 levels, each of which must get a 422 naming the field (tests/server/hostile.py).
# Bounded: SCHEMATHESIS_MAX_EXAMPLES (default 10) per operation and --max-time 300 s.
set -euo pipefail
cd "$(dirname "$0")/../.."
PY=.venv/bin/python
WORK="$(mktemp -d)"
trap 'kill "$SERVER" 2>/dev/null || true; wait "$SERVER" 2>/dev/null || true; rm -rf "$WORK"' EXIT
PORT="$($PY -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')"
PASSWORD="$($PY -c 'import secrets; print(secrets.token_urlsafe(18))')"
printf '%s\n' "$PASSWORD" > "$WORK/pw"
export LIMPACT_DATA_DIR="$WORK/data"
unset LIMPACT_DATABASE_URL
$PY -m server user add ci-admin --role admin --password-file "$WORK/pw" >/dev/null
$PY -m server serve --port "$PORT" --no-controller >"$WORK/server.log" 2>&1 &
SERVER=$!
BASE="http://127.0.0.1:$PORT"
for _ in $(seq 1 100); do
    if $PY -c "import httpx,sys; sys.exit(httpx.get('$BASE/api/v1/health').status_code != 200)" 2>/dev/null; then
        break
    fi
    sleep 0.2
done
TOKEN="$($PY - "$BASE" "$PASSWORD" <<'EOF'
import sys

import httpx

r = httpx.post(sys.argv[1] + "/api/v1/auth/token", data={"username": "ci-admin", "password": sys.argv[2]})
r.raise_for_status()
print(r.json()["access_token"])
EOF
)"
$PY -m tests.server.hostile "$BASE" "$TOKEN"  # first: schemathesis may disable the account
.venv/bin/schemathesis run "$BASE/openapi.json" \
    --header "Authorization: Bearer $TOKEN" \
    --checks all --exclude-checks positive_data_acceptance \
    --exclude-path /api/v1/auth/logout \
    --max-examples "${SCHEMATHESIS_MAX_EXAMPLES:-10}" --max-time 300 \
    --generation-deterministic --no-color --warnings off \
    --report-dir "$WORK/report"
