#!/usr/bin/env bash
# The monitoring tests' tools, idempotent (the second run only checks): Debian's prometheus package,
# which installs both /usr/bin/prometheus and /usr/bin/promtool (bookworm: 2.42). tests/test_monitoring.py
# runs `promtool check config|rules|test rules` on deploy/prometheus/ and a real Prometheus on loopback.
#
# On a host whose init system runs services (not a container with policy-rc.d), the package also starts
# a system Prometheus on :9090 with Debian's own config; the tests do not use it (they start their own
# on a free loopback port). Stop it with `systemctl disable --now prometheus` if it is not wanted.
# Usage: scripts/install-prometheus.sh            (run by `make setup`)
set -euo pipefail

have() { command -v "$1" >/dev/null 2>&1 || [ -x "/usr/bin/$1" ]; }

if ! have prometheus || ! have promtool; then
    if ! command -v apt-get >/dev/null 2>&1; then
        echo "error: prometheus and promtool are missing and this is not a Debian-like system: install Prometheus ≥ 2.42 so both are on PATH" >&2
        exit 1
    fi
    if [ "$(id -u)" -ne 0 ] && ! command -v sudo >/dev/null 2>&1; then
        echo "error: prometheus/promtool are missing and this user cannot apt-get install them: ask for 'apt-get install -y prometheus'" >&2
        exit 1
    fi
    SUDO=""
    [ "$(id -u)" -ne 0 ] && SUDO="sudo"
    echo "installing Debian's prometheus (prometheus + promtool) …"
    $SUDO env DEBIAN_FRONTEND=noninteractive apt-get update -qq -o DPkg::Lock::Timeout=300
    # --no-install-recommends: not prometheus-node-exporter, which the tests do not need.
    $SUDO env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq -o DPkg::Lock::Timeout=300 --no-install-recommends prometheus >/dev/null
fi

PROMETHEUS="$(command -v prometheus || echo /usr/bin/prometheus)"
PROMTOOL="$(command -v promtool || echo /usr/bin/promtool)"
echo "monitoring tests ready: $("$PROMETHEUS" --version 2>&1 | head -n 1), promtool at $PROMTOOL"
