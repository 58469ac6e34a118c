#!/usr/bin/env bash
# Boot a throw-away virtme-ng guest (Debian kernel, software emulation), give it a vcan0, and run
# CMD... inside it; exit with CMD's exit status.
#
#   .ci/vcan/run-in-guest.sh CMD [ARG...]
#
# Why a guest: the host kernel has no SocketCAN (AF_CAN is unsupported), so vcan0 cannot exist on
# the host. The guest boots Debian's kernel (which ships vcan.ko) with the host's files as its
# root, read-only except the output directory. It has no network device: nothing leaves the machine.
# KVM guests hang on these machines, hence --disable-kvm (TCG): expect ~15-30 s to boot and Python
# to run several times slower than on the host.
#
# Inside the guest CMD runs from the repository root with:
#   VCAN_PYTHON  the project's venv interpreter, by full path (the guest's own python3 is Debian's)
#   VCAN_OUT     a directory shared read-write with the host (default runs/vcan/ in the repo)
#   PATH         the venv's bin/ first, so `hil`, `pytest` are the project's
#
# Environment (host side):
#   VCAN_GUEST_TIMEOUT  hard limit for the whole guest, boot included, seconds (default 1200)
#   VCAN_GUEST_MEMORY   guest memory (default 2G)
#   VCAN_GUEST_CPUS     guest CPUs (default 2, the whole machine)
#   VCAN_OUT            host directory for guest output (default <repo>/runs/vcan)
#   VCAN_*              any other is passed on to CMD in the guest (e.g. guest-tests.sh's knobs)
#
# Exit status: CMD's; 124 when the hard timeout hit; 125 when the guest never reported that it ran
# CMD (boot failed, vcan could not be made): always loud, never a silent skip.
set -euo pipefail

here=$(cd "$(dirname "$0")" && pwd)
repo=$(cd "$here/../.." && pwd)

if (($# == 0)); then
    echo "usage: $0 CMD [ARG...]" >&2
    exit 2
fi

timeout_s=${VCAN_GUEST_TIMEOUT:-1200}
memory=${VCAN_GUEST_MEMORY:-2G}
cpus=${VCAN_GUEST_CPUS:-2}
out=${VCAN_OUT:-$repo/runs/vcan}
python_bin=$repo/.venv/bin/python

vng_bin=$here/.venv/bin/vng
if [[ ! -x $vng_bin ]]; then
    echo "run-in-guest: $vng_bin not found; run .ci/vcan/setup.sh first" >&2
    exit 125
fi
if [[ ! -x $python_bin ]]; then
    echo "run-in-guest: project venv interpreter $python_bin not found (python3.11 -m venv .venv && .venv/bin/pip install -e '.[test]')" >&2
    exit 125
fi
kernel=$(bash "$here/find-kernel.sh") || exit 125

mkdir -p "$out"
out=$(cd "$out" && pwd)
status_file=$out/guest-exit-status
rm -f "$status_file" "$out/guest.log"

# The command's own limit inside the guest, leaving time to boot and to shut down cleanly.
if ((timeout_s > 180)); then inner_timeout_s=$((timeout_s - 90)); else inner_timeout_s=$((timeout_s / 2)); fi

# Python under TCG spends most of an import walking 9p, which virtme-ng mounts uncached. The guest
# remounts these read-only trees with cache=loose (they do not change while the guest runs): the
# interpreter's standard library and the project's venv. Measured: numpy+scipy+can+cantools import
# 34-45 s uncached, 13-15 s cached (0.6 s on the host).
stdlib=$("$python_bin" -c 'import sysconfig; print(sysconfig.get_path("stdlib"))')
cached_dirs=("$stdlib" "$repo/.venv")
rodir_args=()
for dir in "${cached_dirs[@]}"; do rodir_args+=(--rodir "$dir"); done
cached_list=$(IFS=:; echo "${cached_dirs[*]}")

# The guest starts with a clean environment: forward the VCAN_* knobs of the guest-side scripts
# (VCAN_STEPS, VCAN_BREATHS, VCAN_DESELECT, ...), not the ones for this script.
forward_env=()
while read -r name; do
    case $name in
        VCAN_GUEST_* | VCAN_OUT | VCAN_PYTHON) ;;
        VCAN_*) forward_env+=("$name=${!name}") ;;
    esac
done < <(compgen -e)

# One shell-quoted string for vng --exec: the guest init script, then CMD... verbatim.
guest_cmd=$(printf '%q ' bash "$here/guest-init.sh" "$repo" "$out" "$python_bin" "$inner_timeout_s" "$cached_list" env "${forward_env[@]}" "$@")

echo "run-in-guest: booting $kernel (TCG, $cpus CPUs, $memory), hard timeout ${timeout_s} s"
start=$SECONDS
set +e
# vng finds its helpers (virtme-run) on PATH. --overlay-rwdir /tmp: a writable /tmp whose writes the
# host never sees (pytest's tmp_path). No --network: the guest has only lo and vcan0.
PATH=$here/.venv/bin:$PATH timeout --kill-after=20 "$timeout_s" \
    "$vng_bin" --disable-kvm --run "$kernel" --memory "$memory" --cpus "$cpus" \
    --rwdir "$out" "${rodir_args[@]}" --overlay-rwdir /tmp --cwd "$repo" --exec "$guest_cmd" </dev/null 2>&1 | cat
# Through a pipe: qemu reopens its console output, which truncates a regular file given as stdout.
vng_status=${PIPESTATUS[0]}
set -e
elapsed=$((SECONDS - start))

if ((vng_status == 124 || vng_status == 137)); then
    echo "run-in-guest: FAILED: hard timeout (${timeout_s} s) hit after ${elapsed} s" >&2
    exit 124
fi
if [[ ! -s $status_file ]]; then
    echo "run-in-guest: FAILED: the guest never reported running the command (vng exit $vng_status after ${elapsed} s): boot failure or vcan setup failure; see output above" >&2
    exit 125
fi
status=$(<"$status_file")
echo "run-in-guest: guest finished in ${elapsed} s (boot + command), command exit status $status"
exit "$status"
