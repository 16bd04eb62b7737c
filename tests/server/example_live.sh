#!/usr/bin/env bash
# examples/scripted_session.py against a live `limpact serve` with its simulated controller.
#
# Used by .ci/run: starts the server (and so the 1 kHz controller on the sim backend) in a
# temporary data directory on a free loopback port, makes a clinician account, runs the example
# right after the start (it waits for the console's readiness itself) with the password in a
# file and the URL and user from the environment, and checks that the last line it prints names
# a bundle that exists and is a zip with a MANIFEST.sha256.
set -euo pipefail
cd "$(dirname "$0")/../.."
PY=.venv/bin/python
WORK="$(mktemp -d)"
trap 'kill "$SERVER" 2>/dev/null || true; wait "$SERVER" 2>/dev/null || true; rm -rf "$WORK"' EXIT
PORT="$($PY -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')"
$PY -c 'import secrets; print(secrets.token_urlsafe(18))' > "$WORK/pw"
export LIMPACT_DATA_DIR="$WORK/data"
export LIMPACT_STATION="ex$$"
unset LIMPACT_DATABASE_URL
$PY -m server user add researcher --role clinician --password-file "$WORK/pw" >/dev/null
# The controller as `limpact serve` starts it (real-time, sim backend), but with the two
# simulated-backend-only allowances of the trial-flow tests: this shared VM stalls a core for
# 20 ms and more now and then, which would trip the example's trial (docs/runtime.md).
$PY -m server serve --port "$PORT" --controller-command \
    "{python} -m controller.cli controller --station {station} --backend {backend} --sim-overrun-streak 1000 --sim-heartbeat-timeout 1.0" \
    >"$WORK/server.log" 2>&1 &
SERVER=$!
export LIMPACT_URL="http://127.0.0.1:$PORT"
export LIMPACT_USER=researcher
# No wait here: the example waits for the console's readiness itself (GET /api/v1/health/ready,
# the server up and its controller attached), which is what this checks too.
OUT="$($PY examples/scripted_session.py --password-file "$WORK/pw" --out "$WORK/exports")" || {
    echo "scripted_session.py failed; server log:" >&2; tail -40 "$WORK/server.log" >&2; exit 1; }
BUNDLE="$(printf '%s\n' "$OUT" | tail -n 1)"
test -f "$BUNDLE"
$PY - "$BUNDLE" <<'PYEOF'
import sys, zipfile
names = zipfile.ZipFile(sys.argv[1]).namelist()
assert "MANIFEST.sha256" in names, names
assert any(n.endswith("_motion.tsv") for n in names), names
print(f"example: bundle {sys.argv[1]} with {len(names)} files")
PYEOF
