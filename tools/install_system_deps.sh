#!/bin/sh
# System packages the tests need (Debian): tcpdump for the loopback-only capture test
# (test/net/test_loopback.py) and iproute2 for the two-host network-namespace test
# (test/net/test_two_hosts.py). Idempotent and quiet: does nothing when both are present.
set -eu

missing=''
command -v tcpdump >/dev/null 2>&1 || [ -x /usr/sbin/tcpdump ] || [ -x /usr/bin/tcpdump ] \
    || missing="$missing tcpdump"
command -v ip >/dev/null 2>&1 || [ -x /usr/sbin/ip ] || [ -x /sbin/ip ] || missing="$missing iproute2"
[ -z "$missing" ] && exit 0

if [ "$(id -u)" -ne 0 ]; then
    echo "install_system_deps.sh: need root to install:$missing (run: sudo apt-get install -y$missing)" >&2
    exit 1
fi
if ! command -v apt-get >/dev/null 2>&1; then
    echo "install_system_deps.sh: apt-get not found; install by hand:$missing" >&2
    exit 1
fi
export DEBIAN_FRONTEND=noninteractive
# A fresh machine has no package lists yet: update only when the install cannot find them.
# shellcheck disable=SC2086
if ! apt-get install -y -qq --no-install-recommends $missing >/dev/null 2>&1; then
    apt-get update -qq >/dev/null \
        || { echo "install_system_deps.sh: apt-get update failed" >&2; exit 1; }
    # shellcheck disable=SC2086
    apt-get install -y -qq --no-install-recommends $missing >/dev/null \
        || { echo "install_system_deps.sh: apt-get install$missing failed" >&2; exit 1; }
fi
echo "install_system_deps.sh: installed$missing"
