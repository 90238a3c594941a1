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
    # shellcheck source=scripts/lib/debian-package.sh
    . "$(dirname "$0")/lib/debian-package.sh"
    debian_install "prometheus and promtool are missing (Prometheus ≥ 2.42)" prometheus
fi

PROMETHEUS="$(command -v prometheus || echo /usr/bin/prometheus)"
PROMTOOL="$(command -v promtool || echo /usr/bin/promtool)"
echo "monitoring tests ready: $("$PROMETHEUS" --version 2>&1 | head -n 1), promtool at $PROMTOOL"
