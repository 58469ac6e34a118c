#!/usr/bin/env bash
# Install, from nothing and idempotently, what the virtme-ng vcan guest needs:
#   - Debian packages: qemu (software emulation), a Debian kernel that has the vcan module,
#     busybox (virtme-ng's guest init uses it), can-utils (candump), iproute2 (ip link).
#   - virtme-ng (vng) from PyPI, in its own venv (.ci/vcan/.venv) so the project's venv keeps
#     exactly the project's declared dependencies.
# Runs as root (CI and the developer machines are root). Prints how long each part took.
set -euo pipefail
cd "$(dirname "$0")"
here=$PWD

export DEBIAN_FRONTEND=noninteractive
packages=(qemu-system-x86 linux-image-amd64 busybox-static can-utils iproute2 kmod)

t0=$SECONDS
missing=()
for p in "${packages[@]}"; do
    dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q 'install ok installed' || missing+=("$p")
done
if ((${#missing[@]})); then
    echo "vcan setup: installing Debian packages: ${missing[*]}"
    apt-get update -q
    # No recommends: they pull firmware, GUI bits and the like that the guest never uses.
    apt-get install -y -q --no-install-recommends "${missing[@]}"
else
    echo "vcan setup: Debian packages already installed"
fi
echo "vcan setup: Debian packages took $((SECONDS - t0)) s"

t1=$SECONDS
venv=$here/.venv
if [[ ! -x $venv/bin/vng ]]; then
    python_bin=$(command -v python3.11 || command -v python3)
    "$python_bin" -m venv "$venv"
    "$venv/bin/pip" install -q 'virtme-ng>=1.30'
fi
echo "vcan setup: virtme-ng $("$venv/bin/vng" --version 2>&1 | head -1) in $venv, took $((SECONDS - t1)) s"

# The kernel the guest boots: the newest installed Debian kernel with a vcan module.
kernel=$(bash "$here/find-kernel.sh")
echo "vcan setup: guest kernel $kernel"
echo "vcan setup: total $((SECONDS - t0)) s"
