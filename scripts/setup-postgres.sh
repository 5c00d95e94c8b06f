#!/usr/bin/env bash
# A throwaway PostgreSQL server for the tests of the PostgreSQL rig store
# (tests/rig_store_postgres.rs, tests/http_rig_store.rs): installs Debian's
# package when the machine lacks it, creates a cluster in a folder of its own,
# starts it on 127.0.0.1 and prints the admin URL as its last line. The tests
# create (and drop) one database each through that URL.
#
#   scripts/setup-postgres.sh start   # prints postgres://…
#   scripts/setup-postgres.sh stop
#
# Env: UPOSE3D_PG_DIR (default /tmp/upose3d-postgres-test), UPOSE3D_PG_PORT (55432).
# As root (CI), the server runs as the `postgres` user, which refuses root.
set -euo pipefail
# Not under the checkout: a root-owned home folder (CI) is closed to the `postgres` user.
dir="${UPOSE3D_PG_DIR:-/tmp/upose3d-postgres-test}"
port="${UPOSE3D_PG_PORT:-55432}"
action="${1:-start}"

bin_dir() {
    # The newest installed major version.
    find /usr/lib/postgresql -maxdepth 3 -path '*/bin/initdb' 2>/dev/null | sort -V | tail -1 | xargs -r dirname
}

if [ -z "$(bin_dir)" ]; then
    echo "setup-postgres: installing Debian's postgresql package" >&2
    export DEBIAN_FRONTEND=noninteractive
    apt-get update -qq >&2 || true
    apt-get install -y -qq --no-install-recommends postgresql >&2
fi
bin="$(bin_dir)"
if [ -z "$bin" ]; then
    echo "setup-postgres: no initdb under /usr/lib/postgresql after installing" >&2
    exit 1
fi

as_owner() {
    if [ "$(id -u)" -eq 0 ]; then
        runuser -u postgres -- "$@"
    else
        "$@"
    fi
}

case "$action" in
stop)
    if [ -f "$dir/data/postmaster.pid" ]; then
        as_owner "$bin/pg_ctl" -D "$dir/data" -m fast -w stop >&2 || true
    fi
    exit 0
    ;;
start) ;;
*)
    echo "usage: $0 start|stop" >&2
    exit 2
    ;;
esac

user="$(id -un)"
if [ "$(id -u)" -eq 0 ]; then
    user=postgres
fi
mkdir -p "$dir"
if [ "$(id -u)" -eq 0 ]; then
    chown postgres "$dir"
fi
if [ ! -f "$dir/data/PG_VERSION" ]; then
    as_owner "$bin/initdb" -D "$dir/data" -U "$user" --auth=trust -E UTF8 >"$dir/initdb.log" 2>&1 ||
        { cat "$dir/initdb.log" >&2; exit 1; }
fi
if ! as_owner "$bin/pg_ctl" -D "$dir/data" status >/dev/null 2>&1; then
    as_owner "$bin/pg_ctl" -D "$dir/data" -l "$dir/server.log" -w -t 60 \
        -o "-p $port -c listen_addresses=127.0.0.1 -k $dir -c max_connections=200 -c fsync=off" start >&2 ||
        { tail -20 "$dir/server.log" >&2; exit 1; }
fi
echo "setup-postgres: PostgreSQL $("$bin/postgres" --version | awk '{print $3}') on 127.0.0.1:$port ($dir)" >&2
echo "postgres://$user@127.0.0.1:$port/postgres"
