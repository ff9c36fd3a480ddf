#!/usr/bin/env bash
# Run the tests marked `vcan` against a real SocketCAN vcan0.
#
#   tests/uml/run-vcan-tests.sh [PYTEST ARGS]
#
# PYTEST ARGS narrow the selection (paths, -k, node ids); without paths, pytest's
# testpaths (tests/) are searched.
#
# Where the kernel has CAN (vcan0 exists, or can be created), they run directly.
# Where it has none (the development and CI machines), a user-mode Linux kernel is
# booted with the host's root file system, creates vcan0 and runs them inside; its
# exit status is the tests' (the kernel's own status says nothing about them).
# Needs (apt): user-mode-linux kmod, and gcc libc6-dev for the xstate shim. Bounded by RODFEED_UML_TIMEOUT_S (default 600).
set -euo pipefail

here=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
repo=$(cd "$here/../.." && pwd)
python="$repo/.venv/bin/python"
timeout_s=${RODFEED_UML_TIMEOUT_S:-600}
pytest_args=(-q -p no:cacheprovider -m vcan "$@")

[ -x "$python" ] || { echo "run-vcan-tests: no venv at $repo/.venv (run ./dev setup)" >&2; exit 2; }

have_vcan0() {
    [ -e /sys/class/net/vcan0 ] && return 0
    # Creating it needs root and a kernel with vcan; failing here is the normal case.
    { modprobe vcan && ip link add dev vcan0 type vcan; } >/dev/null 2>&1 || return 1
}

if have_vcan0; then
    ip link set vcan0 txqueuelen 1000 up 2>/dev/null || true
    cd "$repo"
    exec timeout "$timeout_s" "$python" -m pytest "${pytest_args[@]}"
fi

uml=$(command -v linux.uml || true)
if [ -z "$uml" ]; then
    echo "run-vcan-tests: no vcan0 and no linux.uml (apt-get install user-mode-linux kmod)" >&2
    exit 2
fi

work=$(mktemp -d "${TMPDIR:-/tmp}/rodfeed-uml.XXXXXX")
trap 'rm -rf "$work"' EXIT

# Single-quote a value for the inner /bin/sh script.
sq() { printf "'%s'" "$(printf '%s' "$1" | sed "s/'/'\\\\''/g")"; }

inner="$work/inner.sh"
{
    echo '#!/bin/sh'
    echo "repo=$(sq "$repo")"
    echo "python=$(sq "$python")"
    echo "work=$(sq "$work")"
    printf 'set --'
    for arg in "${pytest_args[@]}"; do printf ' %s' "$(sq "$arg")"; done
    echo
    cat <<'INNER'
# PID 1 of the user-mode kernel: the environment is nearly empty.
export PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin
export HOME=/root LANG=C.UTF-8 LC_ALL=C.UTF-8 TMPDIR=/tmp PYTHONUNBUFFERED=1
export VIRTUAL_ENV="$repo/.venv"
status=125
finish() {
    echo "$status" >"$work/status.tmp" && mv "$work/status.tmp" "$work/status"
    sync
    poweroff -f
}
mount -t proc proc /proc
mount -t sysfs sys /sys
mount -t tmpfs tmpfs /run 2>/dev/null || true
m=/usr/lib/uml/modules/$(uname -r)/kernel
for ko in net/can/can.ko net/can/can-raw.ko drivers/net/can/dev/can-dev.ko \
          drivers/net/can/vcan.ko; do
    insmod "$m/$ko" || { echo "inner: insmod $ko failed" >"$work/output"; finish; }
done
ip link set lo up
if ! { ip link add dev vcan0 type vcan && ip link set vcan0 txqueuelen 1000 up; }; then
    echo "inner: cannot create vcan0" >"$work/output"
    finish
fi
cd "$repo" || finish
"$python" -m pytest "$@" >"$work/output" 2>&1
status=$?
finish
INNER
} >"$inner"
chmod +x "$inner"

# Debian 12's UML cannot restore FPU state on hosts with AVX-512/AMX (a larger XSAVE
# area than it knows): the shim beside this script fixes that (see its comment).
preload=()
if cc=$(command -v cc || command -v gcc); then
    if "$cc" -shared -fPIC -O2 -o "$work/xstate_shim.so" "$here/xstate_shim.c" -ldl \
        2>"$work/cc.log"; then
        preload=(env "LD_PRELOAD=$work/xstate_shim.so")
    else
        echo "run-vcan-tests: cannot build the xstate shim (libc6-dev missing?):" >&2
        cat "$work/cc.log" >&2
    fi
else
    echo "run-vcan-tests: no C compiler: booting UML without the xstate shim" >&2
fi

# No stdin is needed (CI has none): the console reads /dev/null and writes to a log.
# uml_dir: UML keeps its pid/mconsole files there instead of $HOME/.uml (HOME may be unset).
set +e
timeout "$timeout_s" "${preload[@]}" "$uml" mem=1G root=/dev/root rootfstype=hostfs \
    rootflags=/ rw uml_dir="$work" init="$inner" con=null con0=fd:0,fd:1 </dev/null >"$work/console.log" 2>&1
uml_status=$?
set -e

if [ ! -f "$work/status" ]; then
    echo "run-vcan-tests: the user-mode kernel ended (status $uml_status) without a result" >&2
    [ "$uml_status" -eq 124 ] && echo "run-vcan-tests: timed out after ${timeout_s}s" >&2
    tail -n 40 "$work/console.log" >&2 || true
    [ -f "$work/output" ] && cat "$work/output"
    exit 125
fi
status=$(cat "$work/status")
cat "$work/output"
exit "$status"
