#!/usr/bin/env bash
# Bring up a virtual SocketCAN interface for hardware-in-the-loop tests and `rollover demo`.
#   sudo deploy/vcan.sh [IFACE]      (default vcan0)
# On a kernel without CAN (CONFIG_CAN unset, as on the project's build machines; see
# shared/docs/HIL.md) this says so and exits 3; there the tools fall back to
# python-can's in-process virtual bus.
set -euo pipefail
iface="${1:-vcan0}"
if ip link show "$iface" >/dev/null 2>&1; then
    ip link set up "$iface"
    echo "$iface is up"
    exit 0
fi
modprobe vcan 2>/dev/null || true
if ! ip link add dev "$iface" type vcan 2>/dev/null; then
    echo "deploy/vcan.sh: this kernel cannot create a vcan device (no CAN support?)" >&2
    exit 3
fi
ip link set up "$iface"
echo "$iface is up"
