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

# Tests deselected in the guest, loudly, each with its reason. VCAN_DESELECT="" runs them all.
#  - The sensor contract: its [vcan] case differs from the host's [embedded] case only in the CAN
#    bus, which the sensor does not use (the sensor line is a pty either way), so it adds nothing
#    about vcan; and under TCG's slowness it fails in ways that are about the pty rig, 1 run in 3:
#      * EmbeddedRig.inject_serial does a bare os.write on the non-blocking pty master and raises
#        BlockingIOError (EAGAIN) when the slow reader lets the pty buffer fill
#        (test_garbage_and_bad_crcs_are_counted_and_the_stream_resynchronises);
#      * pyserial's "device reports readiness to read but returned no data" on /dev/pts/0
#        (test_samples_arrive_in_sequence_with_advancing_time, test_forged_old_frames_are_dropped_as_out_of_order).
#    The owner of the embedded rig has the details; the blower (CAN) contract runs in full.
# (test_commands_with_bad_checksums_are_refused_by_the_device[vcan], deselected here at first for a
# 50 ms watchdog race under TCG, was made robust by its owner in d7e9dbf and runs again.)
default_deselect="tests/contract/test_sensor_contract.py"
deselect=${VCAN_DESELECT-$default_deselect}

step_pytest() {
    local paths=(tests/vcan) args=()
    # The contract suite joins the moment it has test modules.
    compgen -G 'tests/contract/test_*.py' >/dev/null && paths=(tests/contract "${paths[@]}")
    local test_id
    while read -r test_id; do  # ids separated by spaces or newlines; no glob expansion
        [[ -n $test_id ]] || continue
        echo "guest-tests: NOTE: deselected under TCG (see guest-tests.sh for why): $test_id"
        args+=(--deselect "$test_id")
    done < <(tr ' ' '\n' <<<"$deselect")
    # -p no:cacheprovider: the repository is read-only in the guest.
    "$py" -m pytest -m vcan -p no:cacheprovider -q -rfEs "${args[@]}" "${paths[@]}"
}

breaths=${VCAN_BREATHS:-4}
rig_file=examples/rigs/vcan-standalone.toml
serial_link=/tmp/vent-rc-sensor # the port that $rig_file names
capture=$out/candump.log
# candump writes to the guest's /tmp (memory) and the file is copied out after: a slow write to
# the 9p-shared output directory (mounted sync) stalled candump until its socket overflowed and
# the kernel dropped ~1 % of the frames (seen once in four runs).
capture_tmp=/tmp/candump.log

# stop_process PID NAME: SIGINT, then SIGKILL if it has not gone within 20 s.
stop_process() {
    local pid=$1 name=$2 i
    kill -INT "$pid" 2>/dev/null || return 0
    for ((i = 0; i < 40; i++)); do
        kill -0 "$pid" 2>/dev/null || { wait "$pid" 2>/dev/null; return 0; }
        sleep 0.5
    done
    echo "guest-tests: $name ignored SIGINT for 20 s: killing it"
    kill -KILL "$pid" 2>/dev/null
    wait "$pid" 2>/dev/null
}

step_bench_lockstep() {
    # (Each `--help` probe would cost ~20 s of imports under TCG: the commands are in the tree now,
    # and a missing one fails this step loudly.)
    [[ -f $rig_file ]] || { echo "guest-tests: FAILED: $rig_file is missing"; return 1; }

    rm -f "$capture" "$capture_tmp" "$out"/run-*.json "$out"/bench-serve.log
    # The capture runs from before the rig is up until it has stopped (step c reads it).
    # -r: an 8 MiB socket buffer (root may exceed rmem_max); -d: report kernel drops in the log.
    candump -L -d -r 8388608 vcan0 >"$capture_tmp" &
    local dump_pid=$! serve_pid direct_pid status=0 i
    # the rig records what it served, with the ground truth that never crosses the wire
    "$py" -m hil.cli bench serve --can socketcan:vcan0 --serial "$serial_link" --clock lockstep \
        --seed 0 --record "$out/bench-serve.mcap" >"$out/bench-serve.log" 2>&1 &
    serve_pid=$!
    # The reference: the same breaths with no wire. Run while the rig imports (2 CPUs).
    "$py" -m hil.cli run --rig direct --breaths "$breaths" --seed 0 --json --no-record \
        >"$out/run-direct.json" &
    direct_pid=$!

    # Python imports under TCG take tens of seconds: wait up to 5 minutes for the ready line.
    for ((i = 0; i < 600; i++)); do
        grep -q 'ready:' "$out/bench-serve.log" 2>/dev/null && break
        kill -0 "$serve_pid" 2>/dev/null || break
        sleep 0.5
    done
    if ! grep -q 'ready:' "$out/bench-serve.log"; then
        echo "guest-tests: hil bench serve never became ready ($((i / 2)) s); its output:"
        cat "$out/bench-serve.log"
        stop_process "$serve_pid" "hil bench serve"
        stop_process "$dump_pid" candump
        cp "$capture_tmp" "$capture"
        wait "$direct_pid"
        return 1
    fi
    echo "guest-tests: rig ready after $((i / 2)) s: $(grep 'ready:' "$out/bench-serve.log")"

    local t0
    t0=$(now)
    # 4 breaths of both controllers took ~100 s under TCG (0.33x real time): 600 s is a hang.
    timeout --kill-after=10 600 \
        "$py" -m hil.cli run --rig "$rig_file" --breaths "$breaths" --seed 0 --json --no-record \
        >"$out/run-vcan.json" || status=$?
    echo "guest-tests: hil run --rig $rig_file: exit $status in $(elapsed "$t0") s"
    wait "$direct_pid" || { echo "guest-tests: hil run --rig direct failed"; status=1; }
    stop_process "$serve_pid" "hil bench serve"
    stop_process "$dump_pid" candump
    cp "$capture_tmp" "$capture"
    echo "guest-tests: hil bench serve said:"
    sed 's/^/    /' "$out/bench-serve.log"
    ((status == 0)) || return "$status"
    # Lockstep is deterministic: the wire adds only quantisation (0.005 % seen), so 0.1 % is tight.
    "$py" "$here/check_run.py" "$out/run-vcan.json" "$out/run-direct.json" --rtol 0.001
}

step_capture() {
    if [[ ! -s $capture ]]; then
        echo "guest-tests: SKIPPED: no capture (step b did not run)"
        return 77
    fi
    # What the rig counted (its "stopped" line): every frame it received or sent must be in the
    # capture, none lost on the bus or by candump. 1000 is a floor for the summary, not a target.
    local stats commands status_sent
    stats=$(grep 'hil bench serve: stopped:' "$out/bench-serve.log")
    commands=$(grep -o "'commands': [0-9]*" <<<"$stats" | grep -o '[0-9]*$')
    status_sent=$(grep -o "'status_sent': [0-9]*" <<<"$stats" | grep -o '[0-9]*$')
    if [[ -z $commands || -z $status_sent ]]; then
        echo "guest-tests: FAILED: no frame counts in the rig's stopped line: ${stats:-none}"
        return 1
    fi
    "$py" "$here/check_capture.py" "$capture" --dbc drivers/blower.dbc --min-frames 1000 \
        --expect "BlowerCommand=$commands" --expect "BlowerStatus=$status_sent"
}

# VCAN_STEPS picks steps for local debugging, e.g. VCAN_STEPS="b c"; CI runs all three.
steps=${VCAN_STEPS:-a b c}
t_all=$(now)
[[ " $steps " == *" a "* ]] && run_step a-pytest-vcan step_pytest
[[ " $steps " == *" b "* ]] && run_step b-bench-serve-and-run step_bench_lockstep
[[ " $steps " == *" c "* ]] && run_step c-candump-decode step_capture
echo "guest-tests: total $(elapsed "$t_all") s; passed: ${passed[*]:-none}; failed: ${failed[*]:-none}; skipped: ${skipped[*]:-none}"
((${#failed[@]} == 0))
