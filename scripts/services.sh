# Sourced by scripts/test (bash, `set -euo pipefail`): starts what the tests need and exports
# where it is, then stops what it started when the shell exits.
#   PostgreSQL: a fresh database on 127.0.0.1:5432  -> FLYSCAN_TEST_DATABASE_URL
#   moto S3:    a server on a free loopback port     -> FLYSCAN_TEST_S3_ENDPOINT, _BUCKET,
#               plus AWS_ACCESS_KEY_ID / AWS_SECRET_ACCESS_KEY / AWS_REGION for the clients
#   tus clients: tuspy (pip) and tus-js-client (npm, into the cargo target folder, never the
#               repository)                            -> FLYSCAN_TEST_TUS_JS
# Anything that cannot be started is reported; the tests that need it then fail under CI=true.
# Services already given (the variables set beforehand) are used as they are.

_fs_log() { echo "services.sh: $*" >&2; }

_fs_pg_ready() { pg_isready -q -h 127.0.0.1 -p 5432 2>/dev/null; }

_fs_start_postgres() {
    if ! command -v pg_isready >/dev/null 2>&1; then
        _fs_log "installing PostgreSQL (apt)"
        (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq postgresql) \
            >/dev/null 2>&1 || { _fs_log "could not install PostgreSQL"; return 1; }
    fi
    if ! _fs_pg_ready; then
        local version
        version=$(ls /etc/postgresql 2>/dev/null | sort -V | tail -n1)
        if [ -z "$version" ]; then
            _fs_log "no PostgreSQL cluster in /etc/postgresql"
            return 1
        fi
        _fs_log "starting PostgreSQL $version"
        pg_ctlcluster --skip-systemctl-redirect "$version" main start || return 1
        for _ in $(seq 1 50); do _fs_pg_ready && break; sleep 0.2; done
        _fs_pg_ready || { _fs_log "PostgreSQL did not come up"; return 1; }
    fi
    # A role and a database of our own: trust auth if the machine has it, else created over
    # the local socket as the postgres user (peer auth) with a password.
    _FS_PG_DB="flyscan_test_$$_$(date +%s)"
    local url_base
    if psql -h 127.0.0.1 -U postgres -d postgres -tAc 'SELECT 1' >/dev/null 2>&1; then
        psql -h 127.0.0.1 -U postgres -d postgres -qc "CREATE DATABASE $_FS_PG_DB" || return 1
        url_base="postgres://postgres@127.0.0.1:5432"
        _FS_PG_ADMIN=(psql -h 127.0.0.1 -U postgres -d postgres -qc)
    else
        _FS_PG_ADMIN=(runuser -u postgres -- psql -d postgres -qc)
        "${_FS_PG_ADMIN[@]}" "DO \$\$ BEGIN IF NOT EXISTS (SELECT FROM pg_roles WHERE rolname = 'flyscan_test') THEN CREATE ROLE flyscan_test LOGIN PASSWORD 'flyscan_test'; END IF; END \$\$" || return 1
        "${_FS_PG_ADMIN[@]}" "CREATE DATABASE $_FS_PG_DB OWNER flyscan_test" || return 1
        url_base="postgres://flyscan_test:flyscan_test@127.0.0.1:5432"
    fi
    export FLYSCAN_TEST_DATABASE_URL="$url_base/$_FS_PG_DB"
    _fs_log "PostgreSQL database $_FS_PG_DB"
}

_fs_start_moto() {
    if ! command -v moto_server >/dev/null 2>&1; then
        _fs_log "installing moto (pip)"
        pip install -q 'moto[server]' >/dev/null 2>&1 || { _fs_log "could not install moto"; return 1; }
        hash -r
    fi
    local port
    port=$(python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1]); s.close()')
    moto_server -H 127.0.0.1 -p "$port" >"${TMPDIR:-/tmp}/flyscan-moto-$$.log" 2>&1 &
    _FS_MOTO_PID=$!
    local endpoint="http://127.0.0.1:$port"
    for _ in $(seq 1 100); do
        curl -fs -o /dev/null "$endpoint/" 2>/dev/null && break
        kill -0 "$_FS_MOTO_PID" 2>/dev/null || { _fs_log "moto exited; see its log"; return 1; }
        sleep 0.1
    done
    curl -fs -o /dev/null "$endpoint/" || { _fs_log "moto does not answer on $endpoint"; return 1; }
    export FLYSCAN_TEST_S3_ENDPOINT="$endpoint"
    export FLYSCAN_TEST_S3_BUCKET="flyscan-test"
    export AWS_ACCESS_KEY_ID="testing" AWS_SECRET_ACCESS_KEY="testing" AWS_REGION="us-east-1"
    # moto accepts unsigned requests: create the bucket with a plain PUT.
    curl -fs -o /dev/null -X PUT "$endpoint/$FLYSCAN_TEST_S3_BUCKET" || { _fs_log "could not create the bucket"; return 1; }
    _fs_log "moto S3 at $endpoint (pid $_FS_MOTO_PID)"
}

_fs_stop_services() {
    if [ -n "${_FS_MOTO_PID:-}" ]; then
        kill "$_FS_MOTO_PID" 2>/dev/null || true
        wait "$_FS_MOTO_PID" 2>/dev/null || true
    fi
    if [ -n "${_FS_PG_DB:-}" ]; then
        "${_FS_PG_ADMIN[@]}" "DROP DATABASE IF EXISTS $_FS_PG_DB WITH (FORCE)" 2>/dev/null || true
    fi
}
trap _fs_stop_services EXIT

if [ -z "${FLYSCAN_TEST_DATABASE_URL:-}" ]; then
    _fs_start_postgres || _fs_log "PostgreSQL unavailable: its tests will fail under CI"
fi
if [ -z "${FLYSCAN_TEST_S3_ENDPOINT:-}" ]; then
    _fs_start_moto || _fs_log "moto unavailable: the S3 tests will fail under CI"
fi
# The OpenAPI test validates the document with openapi-spec-validator (Python).
if ! python3 -c 'import openapi_spec_validator' >/dev/null 2>&1; then
    _fs_log "installing openapi-spec-validator (pip)"
    pip install -q openapi-spec-validator >/dev/null 2>&1 || _fs_log "could not install openapi-spec-validator: the OpenAPI test will fail under CI"
fi

# Real tus clients for server/tests/tus_clients.rs: tuspy (Python) and tus-js-client, run with
# the machine's node (installed with apt if missing).
if ! python3 -c 'import tusclient' >/dev/null 2>&1; then
    _fs_log "installing tuspy (pip)"
    pip install -q tuspy >/dev/null 2>&1 || _fs_log "could not install tuspy: its test will fail under CI"
fi
_fs_install_tus_js() {
    local dir="$1"
    if ! command -v node >/dev/null 2>&1 || ! command -v npm >/dev/null 2>&1; then
        _fs_log "installing Node.js (apt)"
        (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq nodejs npm) \
            >/dev/null 2>&1 || { _fs_log "could not install Node.js"; return 1; }
    fi
    _fs_log "installing tus-js-client (npm) into $dir"
    mkdir -p "$dir" &&
        (cd "$dir" && npm install --silent --no-audit --no-fund --no-save 'tus-js-client@^4') >/dev/null 2>&1
}
if [ -z "${FLYSCAN_TEST_TUS_JS:-}" ]; then
    _fs_tus_js="${CARGO_TARGET_DIR:-$PWD/target}/test-clients/tus-js"
    if [ -f "$_fs_tus_js/node_modules/tus-js-client/package.json" ] || _fs_install_tus_js "$_fs_tus_js"; then
        export FLYSCAN_TEST_TUS_JS="$_fs_tus_js"
    else
        _fs_log "tus-js-client unavailable: its test will fail under CI"
    fi
fi
