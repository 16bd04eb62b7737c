#!/usr/bin/env bash
# Start (or reuse) a local PostgreSQL server for the database tests and print its URL.
#
# Used by .ci/run:  export LIMPACT_TEST_POSTGRES_URL="$(bash tests/server/postgres_ci.sh)"
# Installs the Debian package if it is missing (CI runs as root), makes a cluster of its own in
# $LIMPACT_PG_DIR (default /var/tmp/limpact-pg) listening on 127.0.0.1 only, on a free port, and a
# role `limpact` (CREATEDB) with a new random password each run. Idempotent: a running cluster
# is reused. Everything but the URL goes to stderr.
set -euo pipefail

PGDIR="${LIMPACT_PG_DIR:-/var/tmp/limpact-pg}"

if ! compgen -G "/usr/lib/postgresql/*/bin/initdb" >/dev/null; then
    echo "postgres_ci: installing postgresql" >&2
    (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq postgresql) >&2
fi
BIN="$(dirname "$(ls -d /usr/lib/postgresql/*/bin/initdb | sort -V | tail -1)")"

as_pg() {
    if [ "$(id -u)" = 0 ]; then runuser -u postgres -- "$@"; else "$@"; fi
}

new_cluster() {
    rm -rf "$PGDIR"
    mkdir -p "$PGDIR"
    if [ "$(id -u)" = 0 ]; then chown postgres: "$PGDIR"; fi
    as_pg "$BIN/initdb" -D "$PGDIR" -U postgres -E UTF8 --auth-local=trust \
        --auth-host=scram-sha-256 >&2
}
if [ ! -f "$PGDIR/PG_VERSION" ]; then
    new_cluster
fi

# A cluster is reused only if it answers. `pg_ctl status` is not enough: it trusts the PID in
# postmaster.pid, and after a reboot or a restored machine image that PID can belong to another
# process while no server listens (psql then fails with "connection refused").
postmaster_alive() {
    local pid
    pid="$(sed -n 1p "$PGDIR/postmaster.pid" 2>/dev/null)" || return 1
    [ -n "$pid" ] && [ -r "/proc/$pid/cmdline" ] || return 1
    tr '\0' ' ' <"/proc/$pid/cmdline" | grep -q -- "postgres" &&
        [ "$(readlink -f "/proc/$pid/cwd" 2>/dev/null)" = "$(readlink -f "$PGDIR")" ]
}
PORT=""
if [ -f "$PGDIR/postmaster.pid" ]; then
    if postmaster_alive; then
        PORT="$(sed -n 4p "$PGDIR/postmaster.pid")"
        if ! "$BIN/pg_isready" -q -h "$PGDIR" -p "$PORT" -t 60; then
            echo "postgres_ci: the server of $PGDIR (port $PORT) does not answer; restarting it" >&2
            as_pg "$BIN/pg_ctl" -D "$PGDIR" -m fast -w -t 60 stop >&2 || true
            PORT=""
        fi
    else
        echo "postgres_ci: removing the stale $PGDIR/postmaster.pid (no server of its own runs)" >&2
        rm -f "$PGDIR/postmaster.pid" "$PGDIR"/.s.PGSQL.*
    fi
fi
start_cluster() {
    PORT="$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')"
    as_pg "$BIN/pg_ctl" -D "$PGDIR" -l "$PGDIR/server.log" -w -t 60 \
        -o "-p $PORT -k $PGDIR -c listen_addresses=127.0.0.1 -c fsync=off" start >&2
}
if [ -z "$PORT" ]; then
    # The cluster holds nothing worth keeping (each test makes its own database): if a left-over
    # one does not start (say it was copied mid-write with fsync off), it is made anew.
    if ! start_cluster; then
        echo "postgres_ci: the cluster in $PGDIR did not start; its log ends:" >&2
        tail -n 20 "$PGDIR/server.log" >&2 || true
        echo "postgres_ci: making a new cluster in $PGDIR" >&2
        new_cluster
        start_cluster
    fi
fi

PASSWORD="$(python3 -c 'import secrets; print(secrets.token_hex(16))')"
psql_pg() { as_pg "$BIN/psql" -h "$PGDIR" -p "$PORT" -U postgres -d postgres -v ON_ERROR_STOP=1 -qtA "$@"; }
if [ "$(psql_pg -c "SELECT 1 FROM pg_roles WHERE rolname = 'limpact'")" != "1" ]; then
    psql_pg -c "CREATE ROLE limpact LOGIN CREATEDB" >&2
fi
psql_pg -c "ALTER ROLE limpact PASSWORD '$PASSWORD'" >&2

echo "postgresql://limpact:$PASSWORD@127.0.0.1:$PORT/postgres"
