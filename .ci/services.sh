#!/usr/bin/env bash
# Services for the tests: PostgreSQL's binaries (initdb, pg_ctl, postgres) for tests/test_server.py,
# Chromium for tests/test_browser.py, and SLURM with munge and MariaDB for tests/test_clusters.py.
# The tests start their own throwaway PostgreSQL cluster (in a temporary folder, on a free loopback
# port, as an unprivileged user when run as root), `mlflow server` and SLURM cluster, and stop them.
# Installs Debian's `postgresql` package only when the binaries are missing, and exports
# BENCH_PG_BIN (the folder holding them) when sourced, as .ci/run does.
set -euo pipefail

find_pg_bin() {
    local dir
    for dir in "${BENCH_PG_BIN:-}" "$(dirname "$(command -v initdb 2>/dev/null || echo /nonexistent/initdb)")" \
        $(ls -d /usr/lib/postgresql/*/bin 2>/dev/null | sort -t/ -k4 -n -r); do
        if [ -n "$dir" ] && [ -x "$dir/initdb" ] && [ -x "$dir/pg_ctl" ] && [ -x "$dir/postgres" ]; then
            echo "$dir"
            return 0
        fi
    done
    return 1
}

install_debian() {  # install_debian PACKAGE...: from Debian's archive, as root or through sudo
    local sudo=""
    if [ "$(id -u)" != 0 ]; then sudo="sudo"; fi
    echo "services: installing Debian's $*" >&2
    DEBIAN_FRONTEND=noninteractive $sudo apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq --no-install-recommends "$@" >&2
}

if ! pg_bin=$(find_pg_bin); then
    # The package's default cluster (port 5432), if it starts, is not used: the test makes its own.
    install_debian postgresql
    pg_bin=$(find_pg_bin) || { echo "services: postgresql installed but initdb/pg_ctl not found" >&2; exit 1; }
fi
# Chromium for tests/test_browser.py (MLflow's UI and the reports in a real browser), from Debian.
if [ ! -x "${BENCH_CHROMIUM:-/usr/bin/chromium}" ]; then
    install_debian chromium
fi
# A one-node SLURM cluster for tests/test_clusters.py: munge (authentication), slurmctld, slurmd and
# slurmdbd on MariaDB (accounting, which `sacct` and so submitit need). The test writes its own
# slurm.conf and starts and stops the daemons; the packages' own services are not used.
if ! PATH="$PATH:/usr/sbin:/sbin" command -v slurmctld slurmd slurmdbd sbatch munged mariadbd >/dev/null; then
    install_debian munge slurmctld slurmd slurm-client slurmdbd mariadb-server
fi
# As root the test runs PostgreSQL as BENCH_PG_USER (default nobody), which refuses to run as root.
if [ "$(id -u)" = 0 ] && ! id "${BENCH_PG_USER:-nobody}" >/dev/null 2>&1; then
    useradd --system --no-create-home "${BENCH_PG_USER:-nobody}"
fi
export BENCH_PG_BIN="$pg_bin"
echo "services: PostgreSQL binaries in $pg_bin ($("$pg_bin/postgres" --version))" >&2
