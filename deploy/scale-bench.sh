#!/usr/bin/env bash
# Env steps/s of the compose deployment with 1, 2, 4 and 8 actor containers (what scaling
# must give: progress without thrash or OOM on 2 cores). For each count: a fresh project, the
# same job (bench-job.json, the same seed), to the end; then down -v. Counts are taken in turn,
# round after round (METAHRL_BENCH_RUNS), so that a change in the machine's load spreads over
# all of them instead of biasing one.
# Prints one JSON line per job, then one closing JSON array with one entry per count:
#   env_steps          what the job reports at the end
#   job_s              SubmitJob to succeeded, seconds (median over the rounds)
#   env_steps_per_s    env_steps / job_s: end to end, learner updates included (median)
#   reported_per_s     median of the coordinator's JobProgress.env_steps_per_s while running
#   peak_mem_mb        the largest sum of the containers' memory use seen (docker stats)
#   loadavg            the machine's 1-minute load average when each job started: other work
#                      on the same 2 cores shows here
# Skips like deploy/test.sh when no Docker engine answers.
#
# Environment: METAHRL_BENCH_ACTORS (default "1 2 4 8"), METAHRL_BENCH_RUNS (rounds, default 3),
# METAHRL_BENCH_TRANSPORT (iceoryx2 or grpc, default iceoryx2), METAHRL_BENCH_JOB (default
# deploy/bench-job.json), METAHRL_BENCH_TIMEOUT (seconds per job, default 900).
set -euo pipefail
# shellcheck source=deploy/lib.sh
source "$(dirname "${BASH_SOURCE[0]}")/lib.sh"

skip_without_docker
find_compose
find_grpcurl

COUNTS="${METAHRL_BENCH_ACTORS:-1 2 4 8}"
RUNS="${METAHRL_BENCH_RUNS:-3}"
export METAHRL_ACTOR_TRANSPORT="${METAHRL_BENCH_TRANSPORT:-iceoryx2}"
JOB_FILE="${METAHRL_BENCH_JOB:-$deploy_dir/bench-job.json}"
TIMEOUT="${METAHRL_BENCH_TIMEOUT:-900}"
run_id="$(date +%s)-$$"
current=""
trap '[ -z "$current" ] || compose "$current" down -v --remove-orphans -t 30 >/dev/null 2>&1 || true' EXIT

bash "$deploy_dir/build-images.sh" >&2
ensure_env_file
use_free_ports

# mem_mb PROJECT: the project's containers' memory use now, MB.
mem_mb() {
  local ids; ids="$(compose "$1" ps -q)"
  # shellcheck disable=SC2086
  docker stats --no-stream --format '{{.MemUsage}}' $ids | awk '
    { v = $1; u = v; sub(/[0-9.]+/, "", u); sub(/[A-Za-z]+$/, "", v)
      f = (u == "GiB") ? 1024 : (u == "MiB") ? 1 : (u == "KiB") ? 1 / 1024 : 1 / 1048576
      s += v * f }
    END { printf "%.0f", s }'
}

results=()
for round in $(seq "$RUNS"); do
  for n in $COUNTS; do
    current="metahrl-bench-$run_id-$round-$n"
    log "round $round of $RUNS: $n actor(s), transport $METAHRL_ACTOR_TRANSPORT"
    load="$(cut -d' ' -f1 /proc/loadavg)"
    out="$(compose "$current" up -d --scale "actor=$n" 2>&1)" || die "compose up failed for $current: $out"
    wait_project_healthy "$current" 180
    addr="$(api_addr "$current")"
    wait_api "$addr" 60
    job="$(submit_job "$addr" "$JOB_FILE")"
    t0=$SECONDS rates=() peak=0 steps=0
    while :; do
      read -r status _ _ _ _ steps rate _ < <(job_state "$addr" "$job") || die "GetJob $job failed"
      case "$status" in
        succeeded) break ;;
        failed|cancelled) die "$n actors: job $job ended $status: $(rpc "$addr" GetJob "{\"job_id\":\"$job\"}" | json_get error)" ;;
      esac
      [ $((SECONDS - t0)) -lt "$TIMEOUT" ] || die "$n actors: job $job not done after ${TIMEOUT}s"
      [ "$status" = running ] && [ "$rate" != 0 ] && rates+=("$rate")
      m="$(mem_mb "$current")"; [ "$m" -gt "$peak" ] && peak="$m"
      sleep 2
    done
    job_s=$((SECONDS - t0))
    # The job's own count at the end, not the last poll's.
    read -r _ _ _ _ _ steps _ _ < <(job_state "$addr" "$job")
    line="$(python3 -c '
import json, statistics, sys
n, steps, job_s, peak, transport, load = int(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4]), sys.argv[5], float(sys.argv[6])
rates = [float(r) for r in sys.argv[7:]]
print(json.dumps({"actors": n, "transport": transport, "env_steps": steps, "job_s": job_s,
                  "env_steps_per_s": round(steps / max(job_s, 1)),
                  "reported_per_s": round(statistics.median(rates)) if rates else None,
                  "peak_mem_mb": peak, "loadavg": load}))
' "$n" "$steps" "$job_s" "$peak" "$METAHRL_ACTOR_TRANSPORT" "$load" "${rates[@]}")"
    echo "$line"
    results+=("$line")
    compose "$current" down -v --remove-orphans -t 30 >/dev/null 2>&1 || die "down -v failed for $current"
    current=""
  done
done
# One entry per count: medians over the rounds, the load averages seen.
printf '%s\n' "${results[@]}" | python3 -c '
import json, statistics, sys
by = {}
for line in sys.stdin:
    r = json.loads(line)
    by.setdefault(r["actors"], []).append(r)
out = []
for n, rs in sorted(by.items()):
    med = lambda k: statistics.median(r[k] for r in rs if r[k] is not None) if any(r[k] is not None for r in rs) else None
    out.append({"actors": n, "transport": rs[0]["transport"], "rounds": len(rs), "env_steps": rs[0]["env_steps"],
                "job_s": med("job_s"), "env_steps_per_s": round(med("env_steps_per_s")),
                "reported_per_s": round(med("reported_per_s")) if med("reported_per_s") else None,
                "peak_mem_mb": max(r["peak_mem_mb"] for r in rs), "loadavg": [r["loadavg"] for r in rs]})
print(json.dumps(out))
'
