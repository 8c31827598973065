# Sourced by scripts/test (bash, `set -euo pipefail`): starts what the tests need and exports
# where it is, then stops what it started when the shell exits.
#   PostgreSQL: a fresh database on 127.0.0.1:5432  -> FLYSCAN_TEST_DATABASE_URL
#   moto S3:    a server on a free loopback port     -> FLYSCAN_TEST_S3_ENDPOINT, _BUCKET,
#               plus AWS_ACCESS_KEY_ID / AWS_SECRET_ACCESS_KEY / AWS_REGION for the clients
#   tus clients: tuspy (pip) and tus-js-client (npm, into the cargo target folder, never the
#               repository)                            -> FLYSCAN_TEST_TUS_JS
#   browser:    Debian's chromium and chromium-driver (apt) for the dashboard's browser test
#                                                      -> FLYSCAN_TEST_CHROMEDRIVER, _CHROMIUM
#   initdb:     PostgreSQL's server tools (initdb, pg_ctl) for the fault tests' private
#               cluster, which they stop and start  -> FLYSCAN_TEST_PG_BIN
#   tmpfs:      whether this run may mount a small tmpfs (root or CAP_SYS_ADMIN), the fault
#               tests' full disk                     -> FLYSCAN_TEST_TMPFS=1
#   deploy-validators: kubernetes-validate and check-jsonschema (pip, offline schemas) for
#               deploy/'s manifests and compose file  -> on PATH
# Services already given (the variables set beforehand) are used as they are. A service that
# cannot be started makes the sourcing fail (after trying the others), unless the run opts
# out of it by name: FLYSCAN_TEST_SKIP=postgres,s3,openapi-validator,tuspy,tus-js,browser,
# initdb,tmpfs,deploy-validators (or all).
# An opted-out service is not started, and the tests needing it skip and record themselves
# (tests/testenv: the one rule), so that scripts/test can count them on its last line.

_fs_log() { echo "services.sh: $*" >&2; }

# Whether FLYSCAN_TEST_SKIP names $1 (or all).
_fs_opted_out() {
    local s
    IFS=',' read -ra _fs_skips <<<"${FLYSCAN_TEST_SKIP:-}"
    for s in "${_fs_skips[@]}"; do
        s="${s// /}"
        [ "$s" = "$1" ] || [ "$s" = all ] && return 0
    done
    return 1
}
_FS_FAILED=()
# $1 could not be started ($2 says what failed): remembered, and the sourcing fails at the end.
_fs_unavailable() {
    _fs_log "$2: its tests would fail (opt out with FLYSCAN_TEST_SKIP=$1)"
    _FS_FAILED+=("$1")
}
# Whether to start $1: not when the run opted out of it.
_fs_wanted() {
    if _fs_opted_out "$1"; then
        _fs_log "$1 opted out (FLYSCAN_TEST_SKIP): not started, its tests skip"
        return 1
    fi
}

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

if [ -z "${FLYSCAN_TEST_DATABASE_URL:-}" ] && _fs_wanted postgres; then
    _fs_start_postgres || _fs_unavailable postgres "PostgreSQL unavailable"
fi
if [ -z "${FLYSCAN_TEST_S3_ENDPOINT:-}" ] && _fs_wanted s3; then
    _fs_start_moto || _fs_unavailable s3 "moto unavailable"
fi
# The OpenAPI test validates the document with openapi-spec-validator (Python).
if ! python3 -c 'import openapi_spec_validator' >/dev/null 2>&1 && _fs_wanted openapi-validator; then
    _fs_log "installing openapi-spec-validator (pip)"
    pip install -q openapi-spec-validator >/dev/null 2>&1 ||
        _fs_unavailable openapi-validator "could not install openapi-spec-validator"
fi

# Real tus clients for server/tests/tus_clients.rs: tuspy (Python) and tus-js-client, run with
# the machine's node (installed with apt if missing).
if ! python3 -c 'import tusclient' >/dev/null 2>&1 && _fs_wanted tuspy; then
    _fs_log "installing tuspy (pip)"
    pip install -q tuspy >/dev/null 2>&1 || _fs_unavailable tuspy "could not install tuspy"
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
if [ -z "${FLYSCAN_TEST_TUS_JS:-}" ] && _fs_wanted tus-js; then
    _fs_tus_js="${CARGO_TARGET_DIR:-$PWD/target}/test-clients/tus-js"
    if [ -f "$_fs_tus_js/node_modules/tus-js-client/package.json" ] || _fs_install_tus_js "$_fs_tus_js"; then
        export FLYSCAN_TEST_TUS_JS="$_fs_tus_js"
    else
        _fs_unavailable tus-js "tus-js-client unavailable"
    fi
fi

# Headless Chromium and its WebDriver for tests/e2e/dashboard_browser.rs.
_fs_find_browser() {
    _fs_chromedriver=$(command -v chromedriver || true)
    _fs_chromium=$(command -v chromium || true)
    [ -n "$_fs_chromedriver" ] && [ -n "$_fs_chromium" ]
}
if [ -z "${FLYSCAN_TEST_CHROMEDRIVER:-}" ] && _fs_wanted browser; then
    if ! _fs_find_browser; then
        _fs_log "installing chromium and chromium-driver (apt)"
        (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium chromium-driver) \
            >/dev/null 2>&1 || _fs_log "could not install chromium"
        hash -r
    fi
    if _fs_find_browser; then
        export FLYSCAN_TEST_CHROMEDRIVER="$_fs_chromedriver" FLYSCAN_TEST_CHROMIUM="$_fs_chromium"
        _fs_log "browser: $("$_fs_chromium" --version 2>/dev/null || echo chromium) via $_fs_chromedriver"
    else
        _fs_unavailable browser "chromium or chromedriver unavailable"
    fi
fi

# Schema validators of deploy/ (tests/e2e/deploy_config.rs): Kubernetes' schemas ship inside
# kubernetes-validate, the Compose specification inside check-jsonschema (no network at test time).
if ! { command -v kubernetes-validate && command -v check-jsonschema; } >/dev/null 2>&1 &&
    _fs_wanted deploy-validators; then
    _fs_log "installing kubernetes-validate and check-jsonschema (pip)"
    pip install -q kubernetes-validate check-jsonschema >/dev/null 2>&1 && hash -r ||
        _fs_unavailable deploy-validators "could not install kubernetes-validate and check-jsonschema"
fi

# PostgreSQL's server tools for a private cluster (tests/e2e/faults: stopped and started
# while the service runs, never the shared one); Debian's postgresql package has them.
_fs_find_pg_bin() {
    local bin
    bin=$(ls -d /usr/lib/postgresql/*/bin 2>/dev/null | sort -V | tail -n1)
    if [ -z "$bin" ] && command -v pg_ctl >/dev/null 2>&1; then
        bin=$(dirname "$(command -v pg_ctl)")
    fi
    [ -n "$bin" ] && [ -x "$bin/initdb" ] && [ -x "$bin/pg_ctl" ] && echo "$bin"
}
if [ -z "${FLYSCAN_TEST_PG_BIN:-}" ] && _fs_wanted initdb; then
    if ! _fs_find_pg_bin >/dev/null; then
        _fs_log "installing PostgreSQL's server tools (apt)"
        (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq postgresql) \
            >/dev/null 2>&1 || _fs_log "could not install PostgreSQL"
    fi
    if _fs_pg_bin=$(_fs_find_pg_bin); then
        export FLYSCAN_TEST_PG_BIN="$_fs_pg_bin"
        _fs_log "PostgreSQL server tools in $_fs_pg_bin"
    else
        _fs_unavailable initdb "initdb and pg_ctl not found"
    fi
fi
# A size-limited tmpfs for the full-disk test: probed by mounting one (root or CAP_SYS_ADMIN).
if [ -z "${FLYSCAN_TEST_TMPFS:-}" ] && _fs_wanted tmpfs; then
    _fs_probe=$(mktemp -d)
    if mount -t tmpfs -o size=1m tmpfs "$_fs_probe" 2>/dev/null; then
        umount "$_fs_probe"
        export FLYSCAN_TEST_TMPFS=1
        _fs_log "tmpfs mounts allowed (full-disk test)"
    else
        _fs_unavailable tmpfs "this run cannot mount a tmpfs (needs root or CAP_SYS_ADMIN)"
    fi
    rmdir "$_fs_probe"
fi

if [ "${#_FS_FAILED[@]}" -gt 0 ]; then
    _fs_log "could not start: ${_FS_FAILED[*]} (opt out with FLYSCAN_TEST_SKIP=$(IFS=,; echo "${_FS_FAILED[*]}"))"
    return 1
fi
