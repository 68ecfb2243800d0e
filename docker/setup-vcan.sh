#!/usr/bin/env bash
# Create (or remove) a virtual CAN interface on this Linux host, for the compose
# `vcan` profile and for `dualcan ... --interface socketcan --channel vcan0`.
#
#   sudo ./setup-vcan.sh                 # create vcan0 and bring it up (idempotent)
#   sudo ./setup-vcan.sh --down          # remove it
#   ./setup-vcan.sh --dry-run [--down]   # print the commands, change nothing
#   sudo ./setup-vcan.sh --name vcan1    # another name
#
# Needs root (or CAP_NET_ADMIN) and the kernel's vcan module (linux-modules-extra on
# some distributions). Exit codes: 0 done (or nothing to do), 1 failed, 2 bad usage.
set -euo pipefail

name="vcan0"
action="up"
dry_run=0
say="setup-vcan:"

usage() {
    sed -n '2,12s/^# \{0,1\}//p' "$0"
}

die() {
    echo "setup-vcan: error: $*" >&2
    exit 1
}

while [[ $# -gt 0 ]]; do
    case "$1" in
        --down) action="down" ;;
        --up) action="up" ;;
        --dry-run | -n) dry_run=1; say="setup-vcan (dry run, nothing changed):" ;;
        --name)
            [[ $# -ge 2 ]] || { echo "setup-vcan: error: --name needs a value" >&2; exit 2; }
            name="$2"
            shift
            ;;
        -h | --help) usage; exit 0 ;;
        *) echo "setup-vcan: error: unknown argument '$1' (try --help)" >&2; exit 2 ;;
    esac
    shift
done

if [[ ! "$name" =~ ^[A-Za-z0-9_.-]{1,15}$ ]]; then
    echo "setup-vcan: error: '$name' is not a valid interface name (1-15 of A-Z a-z 0-9 _ . -)" >&2
    exit 2
fi

run() {
    echo "+ $*"
    if [[ "$dry_run" -eq 0 ]]; then
        "$@"
    fi
}

exists() {
    ip link show dev "$name" > /dev/null 2>&1
}

if [[ "$dry_run" -eq 0 ]]; then
    [[ "$(uname -s)" == "Linux" ]] || die "vcan needs a Linux kernel (this is $(uname -s))"
    command -v ip > /dev/null || die "'ip' not found: install iproute2"
    hint="sudo $0"
    [[ "$action" == "down" ]] && hint="$hint --down"
    [[ "$(id -u)" -eq 0 ]] || die "must run as root (try: $hint)"
fi

if [[ "$action" == "down" ]]; then
    if [[ "$dry_run" -eq 0 ]] && ! exists; then
        echo "setup-vcan: $name does not exist: nothing to do"
        exit 0
    fi
    run ip link delete dev "$name"
    echo "$say $name removed"
    exit 0
fi

if [[ "$dry_run" -eq 0 ]] && exists; then
    kind="$(ip -details link show dev "$name" | sed -n 's/^ *\(vcan\|can\)\b.*/\1/p' | head -n 1)"
    [[ "$kind" == "vcan" ]] || die "$name exists but is not a vcan interface; pick another --name"
    echo "setup-vcan: $name already exists"
else
    if [[ "$dry_run" -eq 1 ]]; then
        run modprobe vcan
    elif [[ ! -d /sys/module/vcan ]]; then
        # `ip link add ... type vcan` also asks the kernel to load the module itself,
        # so a failure here is only a warning.
        if command -v modprobe > /dev/null; then
            run modprobe vcan || echo "setup-vcan: warning: 'modprobe vcan' failed; trying anyway" >&2
        else
            echo "setup-vcan: warning: no modprobe here; relying on the kernel to load vcan" >&2
        fi
    fi
    run ip link add dev "$name" type vcan \
        || die "cannot create $name: is the vcan module available (linux-modules-extra-\$(uname -r) on Ubuntu)? In a container, run this on the host instead."
    echo "$say $name created"
fi
run ip link set up "$name"
echo "$say $name is up; try: candump $name   or   python -m can.viewer -i socketcan -c $name"
