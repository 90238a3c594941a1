# Sourced by scripts/install-*.sh: install Debian packages with apt-get (as root, or through sudo), or
# stop with a message that says what to install or whom to ask.
#   debian_install "WHAT IS MISSING" PACKAGE...
debian_install() {
    local missing="$1"
    shift
    if ! command -v apt-get >/dev/null 2>&1; then
        echo "error: $missing and this is not a Debian-like system: install $* (or their upstream builds) so they are on PATH" >&2
        exit 1
    fi
    if [ "$(id -u)" -ne 0 ] && ! command -v sudo >/dev/null 2>&1; then
        echo "error: $missing and this user cannot apt-get install it: ask for 'apt-get install -y $*'" >&2
        exit 1
    fi
    local sudo=""
    [ "$(id -u)" -ne 0 ] && sudo="sudo"
    echo "installing Debian's $* …"
    $sudo env DEBIAN_FRONTEND=noninteractive apt-get update -qq -o DPkg::Lock::Timeout=300
    # --no-install-recommends: not what the packages only suggest (e.g. prometheus-node-exporter).
    if ! $sudo env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq -o DPkg::Lock::Timeout=300 \
            --no-install-recommends "$@" >/dev/null; then
        echo "error: apt-get could not install $* (see above)" >&2
        exit 1
    fi
}
