#!/usr/bin/env bash
# Kill loop: replays a simulated rail session through replay → segment → integrate → record
# and SIGKILLs one stage again and again at random moments (0.1–0.5 s apart), then checks
# that the recording has every sample once, in order, with no GAP flag.
#
#   scripts/kill-loop.sh STAGE [KILLS]     STAGE: source, segment, integrate or sink
#
# Exit 0 when the run drained and the recording is whole, 1 otherwise.
set -euo pipefail

stage=${1:?usage: scripts/kill-loop.sh STAGE [KILLS]}
kills=${2:-60}
root=$(cd "$(dirname "$0")/.." && pwd)
calflow=${CALFLOW:-$root/target/release/calflow}
work=$(mktemp -d)
launcher=
trap 'if [[ -n $launcher ]]; then kill -TERM "$launcher" 2>/dev/null || true; wait "$launcher" 2>/dev/null || true; fi; rm -rf "$work"' EXIT

cd "$work"
"$calflow" sim rail --seed 3 --out session.csv 2>/dev/null
cat > pipeline.toml <<'EOF'
name = "killloop"

[supervisor]            # restart at once, and never give up: the crashes are the test
restart_backoff_ms = 50
restart_backoff_max_ms = 100
max_restarts = 100000

[stages.source]
kind = "replay"
path = "session.csv"
speed = 4

[stages.segment]
kind = "segment"
input = "source"

[stages.integrate]
kind = "integrate"
inputs = { samples = "segment/samples", segments = "segment/segments" }

[stages.sink]
kind = "record"
input = "segment/samples"
path = "out.csv"
EOF
"$calflow" run pipeline.toml --name "killloop_$$" --status-every 0 2>run.log &
launcher=$!
sleep 2
killed=0
for _ in $(seq 1 "$kills"); do
  for pid in $(pgrep -P "$launcher" || true); do
    if [[ $(tr '\0' ' ' <"/proc/$pid/cmdline" 2>/dev/null) == *"stage $stage "* ]]; then
      kill -KILL "$pid" && killed=$((killed + 1))
    fi
  done
  sleep "0.$((RANDOM % 4 + 1))$((RANDOM % 10))"
done
status=0
wait "$launcher" || status=$?
launcher=
samples=$(($(wc -l <session.csv) - 1))
echo "killed $stage $killed times; run exit $status; $(grep -c 'resuming from the checkpoint' run.log || true) resumes, $(grep -c 'recreating it' run.log || true) half-made services made again"
# Columns of the recording: t,ax,ay,az,temp,seq,flags.
awk -F, -v n="$samples" 'NR > 1 {
    if ($6 != NR - 2) { printf "seq %s at row %d: a hole or a repeat\n", $6, NR - 1; bad = 1; exit }
    if ($7 % 2 == 1) { printf "GAP at seq %s\n", $6; bad = 1; exit }
    rows++
  }
  END {
    if (!bad && rows != n) { printf "%d of %d samples recorded\n", rows, n; bad = 1 }
    if (bad) exit 1
    printf "recording whole: %d samples, every seq once, no GAP\n", rows
  }' out.csv && [[ $status == 0 ]]
