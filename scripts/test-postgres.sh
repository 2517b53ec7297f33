#!/usr/bin/env bash
# Starts a throwaway PostgreSQL server for the server's test suite and prints its URL:
#   export ICOD_TEST_POSTGRES="$(scripts/test-postgres.sh)"
# Debian's PostgreSQL (installed when absent); a fresh cluster under DIR (default: a new
# temporary directory), trust authentication on 127.0.0.1 only, C collation so text sorts
# bytewise as in SQLite. Stop it, and remove DIR, with `scripts/test-postgres.sh --stop DIR`.
set -euo pipefail
# initdb refuses to run as root: the cluster belongs to the postgres user when we are root.
run() { if [ "$(id -u)" = 0 ]; then su postgres -s /bin/sh -c "$*"; else sh -c "$*"; fi; }
if [ "${1:-}" = --stop ]; then
  DIR="${2:?--stop needs the directory the server was started in}"
  bin=$(ls -d /usr/lib/postgresql/*/bin | sort -V | tail -1)
  run "$bin/pg_ctl -D '$DIR/data' -m fast -w stop" >/dev/null
  rm -rf "$DIR"
  exit 0
fi
# A free port unless one is given: a second copy (another checkout's CI) must not collide.
PORT="${ICOD_TEST_POSTGRES_PORT:-$(python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')}"
DIR="${1:-$(mktemp -d /tmp/icod-pg.XXXXXX)}"
bin=$(ls -d /usr/lib/postgresql/*/bin 2>/dev/null | sort -V | tail -1 || true)
if [ -z "$bin" ]; then
  apt-get update >&2 && DEBIAN_FRONTEND=noninteractive apt-get install -y postgresql >&2
  bin=$(ls -d /usr/lib/postgresql/*/bin | sort -V | tail -1)
fi
mkdir -p "$DIR"
[ "$(id -u)" = 0 ] && chown postgres "$DIR"
run "$bin/initdb -D '$DIR/data' -U postgres --auth=trust --locale=C -E UTF8" >"$DIR/initdb.log" 2>&1 \
  || { cat "$DIR/initdb.log" >&2; exit 1; }
run "$bin/pg_ctl -D '$DIR/data' -l '$DIR/server.log' -w -o \"-p $PORT -k '$DIR' -c listen_addresses=127.0.0.1 -c max_connections=400 -c fsync=off\" start" >&2 \
  || { cat "$DIR/server.log" >&2; exit 1; }
echo "postgres://postgres@127.0.0.1:$PORT/postgres"
