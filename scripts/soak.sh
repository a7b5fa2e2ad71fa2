#!/usr/bin/env bash
# Soak: runs the demo's simulator pipeline at 1 kHz in real time, looping, for SECONDS, and
# samples every stage's resident memory and CPU from /proc every PERIOD seconds. Prints one
# table row per sample and, at the end, a verdict per stage: flat when the mean anonymous
# memory of the last third of the run is within 10 % (or 2 MiB) of the first third's.
#
# Anonymous memory (RssAnon: heap and stacks) is where a leak grows. The whole RSS also
# counts the executable's pages, read in the first time a path of code runs (the estimator's
# first solve, hundreds of KiB at once), which is no growth of what the stage holds.
#
#   scripts/soak.sh SECONDS [PERIOD [NAME]]      (exit 0 flat, 1 growing, 2 run failed)
#
# NAME (default soak_PID) names the pipeline, so that a soak does not share streams with
# another soak or a test running at the same time.
set -euo pipefail

seconds=${1:?usage: scripts/soak.sh SECONDS [PERIOD [NAME]]}
period=${2:-5}
name=${3:-soak_$$}
root=$(cd "$(dirname "$0")/.." && pwd)
calflow=${CALFLOW:-$root/target/release/calflow}
work=$(mktemp -d)
log="$work/samples.tsv"
launcher=
trap 'if [[ -n $launcher ]]; then kill -TERM "$launcher" 2>/dev/null || true; wait "$launcher" 2>/dev/null || true; fi; rm -rf "$work"' EXIT

cd "$work"
"$calflow" run "$root/pipelines/demo.toml" --name "$name" --status-every 0 \
    --set source.loop=true --set source.rate=1000 --set source.speed=1 2>"$work/run.log" &
launcher=$!
ticks=$(getconf CLK_TCK)
sleep 2

# stage name, pid: the launcher's children are `calflow stage NAME`.
stages() {
    for pid in $(cat /proc/"$launcher"/task/*/children 2>/dev/null); do
        printf '%s %s\n' "$(tr '\0' ' ' </proc/"$pid"/cmdline | awk '{print $3}')" "$pid"
    done
}

printf 'time_s\tstage\tpid\trss_kib\tanon_kib\tcpu_pct\n' | tee "$log"
declare -A last_cpu
start=$(date +%s)
while (( $(date +%s) - start < seconds )); do
    kill -0 "$launcher" 2>/dev/null || { echo "soak: calflow run exited early" >&2; cat "$work/run.log" >&2; exit 2; }
    now=$(( $(date +%s) - start ))
    while read -r stage pid; do
        [[ -r /proc/$pid/stat ]] || continue
        rss=$(awk '/^VmRSS/ {print $2}' /proc/"$pid"/status)
        anon=$(awk '/^RssAnon/ {print $2}' /proc/"$pid"/status)
        cpu=$(awk '{print $14 + $15}' /proc/"$pid"/stat)
        prev=${last_cpu[$pid]:-$cpu}
        last_cpu[$pid]=$cpu
        pct=$(awk -v d=$((cpu - prev)) -v t="$ticks" -v p="$period" 'BEGIN {printf "%.1f", 100 * d / t / p}')
        printf '%s\t%s\t%s\t%s\t%s\t%s\n' "$now" "$stage" "$pid" "$rss" "$anon" "$pct" | tee -a "$log"
    done < <(stages)
    sleep "$period"
done

# Verdict: mean anonymous memory of the first and last thirds of the samples, per stage.
awk -F'\t' -v total="$seconds" '
    NR > 1 { n[$2]++; t[$2, n[$2]] = $1; r[$2, n[$2]] = $5 }
    END {
        grew = 0
        for (s in n) {
            third = int(n[s] / 3); if (third < 1) third = 1
            a = 0; b = 0
            for (i = 1; i <= third; i++) { a += r[s, i]; b += r[s, n[s] - third + i] }
            a /= third; b /= third
            flat = (b - a <= 0.10 * a || b - a <= 2048)
            if (!flat) grew = 1
            printf "%-10s first third %8.0f KiB, last third %8.0f KiB: %s\n", s, a, b, flat ? "flat" : "GROWING"
        }
        exit grew
    }' "$log"
