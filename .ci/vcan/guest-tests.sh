#!/usr/bin/env bash
# What runs inside the virtme-ng guest (via run-in-guest.sh), each step timed:
#   a. the vcan tests: the contract suite over socketcan:vcan0 (tests/contract, `-m vcan`) and the
#      SocketCAN smoke tests (tests/vcan);
#   b. `hil bench serve --can socketcan:vcan0` and `hil run --rig` as two processes, a few breaths
#      in lockstep, asserting the RC converges;
#   c. a `candump -L vcan0` capture of (b)'s traffic decoded against drivers/blower.dbc.
# Exits non-zero if any step that ran failed. A step whose commands are not in the tree yet is
# reported as SKIPPED with the reason.
set -uo pipefail

py=${VCAN_PYTHON:?run this through .ci/vcan/run-in-guest.sh}
out=${VCAN_OUT:?run this through .ci/vcan/run-in-guest.sh}
here=$(cd "$(dirname "$0")" && pwd)
repo=$(cd "$here/../.." && pwd)
cd "$repo"

passed=() failed=() skipped=()

now() { date +%s.%N; }
elapsed() { awk -v a="$1" -v b="$(now)" 'BEGIN { printf "%.1f", b - a }'; }

# run_step NAME FUNCTION: time it; the function returns 0 ok, 77 skipped, anything else failed.
run_step() {
    local name=$1 fn=$2 t0 status
    echo "=== guest-tests: step $name ==="
    t0=$(now)
    "$fn"
    status=$?
    local dt
    dt=$(elapsed "$t0")
    case $status in
        0) passed+=("$name"); echo "=== guest-tests: step $name passed in $dt s ===" ;;
        77) skipped+=("$name"); echo "=== guest-tests: step $name SKIPPED ($dt s) ===" ;;
        *) failed+=("$name"); echo "=== guest-tests: step $name FAILED (exit $status) in $dt s ===" ;;
    esac
}

# Tests known to fail under software emulation for timing reasons that are not about vcan; each is
# deselected loudly, with the reason. VCAN_DESELECT="" runs everything.
#  - bad_checksums: after the last valid command the test sends a forged frame and waits for the
#    status bit; under TCG that takes longer than the device's 50 ms real-time watchdog, which
#    trips and zeroes the set-point (seen: fault_bits 0x21 = WATCHDOG|SAFE_STATE), so the test's
#    "set-point still 12 mbar" check fails for a reason unrelated to the checksum.
default_deselect="tests/contract/test_blower_contract.py::test_commands_with_bad_checksums_are_refused_by_the_device[vcan]"
deselect=${VCAN_DESELECT-$default_deselect}

step_pytest() {
    local paths=(tests/vcan) args=()
    # The contract suite joins the moment it has test modules.
    compgen -G 'tests/contract/test_*.py' >/dev/null && paths=(tests/contract "${paths[@]}")
    for test_id in $deselect; do
        echo "guest-tests: NOTE: deselected under TCG (timing, see guest-tests.sh): $test_id"
        args+=(--deselect "$test_id")
    done
    # -p no:cacheprovider: the repository is read-only in the guest.
    "$py" -m pytest -m vcan -p no:cacheprovider -q -rfEs "${args[@]}" "${paths[@]}"
}

step_bench_lockstep() {
    echo "guest-tests: SKIPPED: not wired yet"
    return 77
}

step_capture() {
    echo "guest-tests: SKIPPED: needs step b's traffic"
    return 77
}

t_all=$(now)
run_step a-pytest-vcan step_pytest
run_step b-bench-serve-and-run step_bench_lockstep
run_step c-candump-decode step_capture
echo "guest-tests: total $(elapsed "$t_all") s; passed: ${passed[*]:-none}; failed: ${failed[*]:-none}; skipped: ${skipped[*]:-none}"
((${#failed[@]} == 0))
