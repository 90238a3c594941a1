#!/usr/bin/env bash
# The deployment check's Alertmanager, idempotent (the second run only checks): Debian's
# prometheus-alertmanager (bookworm: 0.25), which installs /usr/bin/prometheus-alertmanager.
# tests/deploy/ starts its own on the GPU namespace's loopback with a config of its own; a system
# Alertmanager that the package may start on a host with a service manager is not used (stop it with
# `systemctl disable --now prometheus-alertmanager` if it is not wanted).
# Usage: scripts/install-alertmanager.sh            (run by `make deploy-check`)
set -euo pipefail

ALERTMANAGER=/usr/bin/prometheus-alertmanager

if ! command -v prometheus-alertmanager >/dev/null 2>&1 && [ ! -x "$ALERTMANAGER" ]; then
    # shellcheck source=scripts/lib/debian-package.sh
    . "$(dirname "$0")/lib/debian-package.sh"
    debian_install "prometheus-alertmanager is missing (Alertmanager ≥ 0.25; make deploy-check needs it)" \
        prometheus-alertmanager
fi

ALERTMANAGER="$(command -v prometheus-alertmanager || echo "$ALERTMANAGER")"
echo "deploy check ready: $("$ALERTMANAGER" --version 2>&1 | head -n 1)"
