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
    if ! command -v apt-get >/dev/null 2>&1; then
        echo "error: prometheus-alertmanager is missing and this is not a Debian-like system: install Alertmanager ≥ 0.25 as prometheus-alertmanager on PATH" >&2
        exit 1
    fi
    if [ "$(id -u)" -ne 0 ] && ! command -v sudo >/dev/null 2>&1; then
        echo "error: prometheus-alertmanager is missing and this user cannot apt-get install it: ask for 'apt-get install -y prometheus-alertmanager'" >&2
        exit 1
    fi
    SUDO=""
    [ "$(id -u)" -ne 0 ] && SUDO="sudo"
    echo "installing Debian's prometheus-alertmanager …"
    $SUDO env DEBIAN_FRONTEND=noninteractive apt-get update -qq -o DPkg::Lock::Timeout=300
    if ! $SUDO env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq -o DPkg::Lock::Timeout=300 \
            --no-install-recommends prometheus-alertmanager >/dev/null; then
        echo "error: apt-get could not install prometheus-alertmanager (see above): make deploy-check needs it" >&2
        exit 1
    fi
fi

ALERTMANAGER="$(command -v prometheus-alertmanager || echo "$ALERTMANAGER")"
echo "deploy check ready: $("$ALERTMANAGER" --version 2>&1 | head -n 1)"
