# shellcheck shell=bash
# Helpers shared by deploy/test.sh, deploy/scale-bench.sh and deploy/swarm-test.sh; sourced, not
# run. Every helper fails loudly (die) with what it waited for and what it saw instead.

deploy_dir="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
repo_root="$(cd "$deploy_dir/.." && pwd)"
script_name="$(basename "$0" .sh)"

log() { echo "[$script_name $(date +%H:%M:%S)] $*" >&2; }
die() { echo "[$script_name] FAIL: $*" >&2; exit 1; }
# A command that fails outside die (set -e) names itself, so no failure is silent.
set -E
trap 'echo "[$script_name] FAIL: \`$BASH_COMMAND\` exited $? (${BASH_SOURCE[0]##*/} line $LINENO)" >&2' ERR

# The tiny job's results are a pure function of the code and the job file: a refactoring must
# leave them alone, under compose (test.sh) and as a stack (swarm-test.sh). A change meant to
# change results (a new default, a fixed bug) updates this line in the same commit and says why.
# shellcheck disable=SC2034 # read by test.sh and swarm-test.sh, which source this file
TINY_DIGEST=3b0547b6bd576e9118576d93c8815319d1cd49745614f843fd00e278be98f936

# skip_without_docker: the tests need a Docker engine; without one they say why and pass, so
# that `.ci/run` works on machines that have none.
skip_without_docker() {
  local err
  if ! err="$(docker info 2>&1 >/dev/null)"; then
    echo "$script_name: skipped: no Docker engine answers (docker info: $(echo "$err" | tail -n 1))"
    exit 0
  fi
}

# COMPOSE: Compose v2 (`docker compose`) if present, else the standalone docker-compose (Debian
# bookworm ships 1.29). Both read deploy/docker-compose.yml.
find_compose() {
  if docker compose version >/dev/null 2>&1; then
    COMPOSE=(docker compose)
  elif command -v docker-compose >/dev/null 2>&1; then
    COMPOSE=(docker-compose)
  else
    die "a Docker engine answers but neither \`docker compose\` nor docker-compose is installed"
  fi
}

# GRPCURL: the pinned grpcurl that scripts/setup.sh installs.
find_grpcurl() {
  GRPCURL="$repo_root/.tools/bin/grpcurl"
  [ -x "$GRPCURL" ] || bash "$repo_root/scripts/setup.sh"
  [ -x "$GRPCURL" ] || die "scripts/setup.sh did not install .tools/bin/grpcurl"
}

# CLIENT: the `metahrl job` client of the host's build, the binary the image ships.
find_client() {
  CLIENT="$repo_root/target/release/metahrl"
  "$CLIENT" job --help >/dev/null 2>&1 || die "target/release/metahrl has no \`job\` client (make build)"
}

# client ADDR ARGS...: `metahrl job ARGS` against ADDR (host:port), run from the repository root
# with no METAHRL_TOKEN, so that the token comes from deploy/metahrl.env as a user's would.
# CLIENT_TIMEOUT=S before the call bounds it to S seconds (exit 124 when it runs out).
client() {
  local addr="$1"; shift
  (cd "$repo_root" && env -u METAHRL_TOKEN METAHRL_ADDR="http://$addr" \
    ${CLIENT_TIMEOUT:+timeout "$CLIENT_TIMEOUT"} "$CLIENT" job "$@")
}

# ensure_env_file: deploy/metahrl.env with random tokens, and the .env files naming it
# (build-images.sh makes the same files).
ensure_env_file() {
  ENV_FILE="$deploy_dir/metahrl.env"
  if [ ! -f "$ENV_FILE" ]; then
    bash "$deploy_dir/build-images.sh" base
  else
    bash "$deploy_dir/build-images.sh" env
  fi
  # Read, not sourced: the file is data for containers, and a stray shell construct in it must
  # not run here.
  TOKEN="$(sed -n 's/^METAHRL_TOKEN=//p' "$ENV_FILE" | tail -n 1)"
  [ -n "$TOKEN" ] || die "deploy/metahrl.env has no METAHRL_TOKEN= line"
}

# compose PROJECT ARGS...: compose on deploy/docker-compose.yml under a project name.
compose() {
  local project="$1"; shift
  "${COMPOSE[@]}" -f "$deploy_dir/docker-compose.yml" -p "$project" "$@"
}

# Publish every port on a free host port chosen by Docker, on loopback: runs never collide with
# each other or with a deployment already on the default ports.
use_free_ports() {
  export METAHRL_PUBLISH_ADDR=127.0.0.1
  export METAHRL_API_PORT='' METAHRL_LEARNER_PORT='' METAHRL_ACTOR_PORT=''
  export METAHRL_COORDINATOR_METRICS_PORT='' METAHRL_LEARNER_METRICS_PORT=''
}

# free_port: a TCP port nobody listens on now (for the swarm, where an empty published port
# does not work: stack deploy keeps only one of a service's ports that have none).
free_port() {
  python3 -c 'import socket; s = socket.socket(); s.bind(("", 0)); print(s.getsockname()[1])'
}

# api_addr PROJECT: host:port of the coordinator's published job API.
api_addr() {
  local a
  a="$(compose "$1" port coordinator 50051 2>/dev/null | tail -n 1)"
  [ -n "$a" ] || die "project $1: the coordinator's port 50051 is not published (is it running?)"
  echo "${a/0.0.0.0/127.0.0.1}"
}

# rpc ADDR METHOD [JSON]: one authenticated unary call; prints the response JSON.
rpc() {
  local addr="$1" method="$2" body="${3-}"
  [ -n "$body" ] || body='{}'
  "$GRPCURL" -plaintext -max-time 30 -H "authorization: Bearer $TOKEN" -d "$body" "$addr" \
    "metahrl.v1.Coordinator/$method"
}

# wait_healthy CONTAINER TIMEOUT_S: until docker reports the container healthy.
wait_healthy() {
  local c="$1" timeout="$2" start=$SECONDS state
  while :; do
    state="$(docker inspect -f '{{.State.Status}}/{{if .State.Health}}{{.State.Health.Status}}{{end}}/{{.RestartCount}}' "$c" 2>/dev/null || echo gone//)"
    case "$state" in
      running/healthy/*) return 0 ;;
      exited/*|dead/*|gone/*|restarting/*|*/*/[1-9]*)
        # A crash while starting up does not heal by waiting: say so now, with its last words.
        die "container $(docker inspect -f '{{.Name}}' "$c" 2>/dev/null || echo "$c") is $state (status/health/restarts) while waiting for it to become healthy; its last log lines:
$(docker logs --tail 5 "$c" 2>&1)" ;;
    esac
    [ $((SECONDS - start)) -lt "$timeout" ] \
      || die "container $(docker inspect -f '{{.Name}}' "$c") not healthy after ${timeout}s (status/health/restarts: $state); its last log lines:
$(docker logs --tail 5 "$c" 2>&1)"
    sleep 1
  done
}

# wait_project_healthy PROJECT TIMEOUT_S: every container of the project healthy, the learner
# first: the others' health depends on it, so a learner that cannot start is what gets named.
wait_project_healthy() {
  local p="$1" timeout="$2" svc c
  for svc in learner coordinator actor; do
    for c in $(compose "$p" ps -q "$svc"); do
      wait_healthy "$c" "$timeout"
    done
  done
}

# wait_api ADDR TIMEOUT_S: until `grpcurl list` names the job API (reflection needs no token).
wait_api() {
  local addr="$1" timeout="$2" start=$SECONDS out
  while :; do
    out="$("$GRPCURL" -plaintext -max-time 5 "$addr" list 2>&1 || true)"
    if grep -qx 'metahrl.v1.Coordinator' <<<"$out"; then
      return 0
    fi
    [ $((SECONDS - start)) -lt "$timeout" ] || die "grpcurl list on $addr did not name metahrl.v1.Coordinator after ${timeout}s; last answer: $out"
    sleep 1
  done
}

# json_get FIELD...: reads JSON on stdin, prints the first present field (dotted path) or "".
json_get() {
  python3 -c '
import json, sys
d = json.load(sys.stdin)
for path in sys.argv[1:]:
    v = d
    for k in path.split("."):
        v = v.get(k) if isinstance(v, dict) else None
    if v is not None:
        print(v)
        break
else:
    print("")
' "$@"
}

# submit_job ADDR FILE: submits the JobSpec request in FILE, prints the job id.
submit_job() {
  local addr="$1" file="$2" out id
  out="$(rpc "$addr" SubmitJob "$(cat "$file")" 2>&1)" || die "SubmitJob refused $file: $out"
  id="$(json_get jobId job_id <<<"$out")"
  [ -n "$id" ] || die "SubmitJob returned no job id: $out"
  log "submitted $(basename "$file") as $id (planned env steps: $(json_get plannedEnvSteps <<<"$out"))"
  echo "$id"
}

# job_state ADDR JOB: one line
# "status stage unit unit_index iteration env_steps env_steps_per_s iterations_total running".
# unit and iteration are those of the unit that reported last; running lists every running
# unit as unit:iteration,unit:iteration (or -), since with units running at once a fast one can
# be the last reporter at nearly every poll.
job_state() {
  rpc "$1" GetJob "{\"job_id\":\"$2\"}" | python3 -c '
import json, sys
j = json.load(sys.stdin)
p = j.get("progress", {})
running = ",".join("{}:{}".format(u.get("unit"), u.get("iteration", 0)) for u in p.get("running", [])) or "-"
print(j.get("status", "?"), p.get("stage", "-") or "-", p.get("unit", "-") or "-",
      p.get("unitIndex", 0), p.get("iteration", 0), p.get("envSteps", 0), p.get("envStepsPerS", 0),
      p.get("iterationsTotal", 0), running)
'
}

# running_iteration RUNNING UNIT: UNIT's iteration in job_state's running field, or nothing
# when it is not running.
running_iteration() {
  local entry
  for entry in ${1//,/ }; do
    if [ "${entry%:*}" = "$2" ]; then
      echo "${entry##*:}"
      return 0
    fi
  done
}

# results_digest ADDR JOB EXPECT_TABLE1 EXPECT_FIGURE2 EXPECT_TABLE2: prints the job's result
# digest. The server's results_digest when it sends one, else sha256 over the canonical JSON of
# table1, figure2 and table2 (sorted keys, no spaces). Refuses results with a row count other
# than the job implies, so two empty result sets cannot pass as equal.
results_digest() {
  local out
  out="$(rpc "$1" GetResults "{\"job_id\":\"$2\"}" 2>&1)" || die "GetResults $2: $out"
  python3 -c '
import hashlib, json, sys
r = json.loads(sys.stdin.read())
want = {"table1": int(sys.argv[1]), "figure2": int(sys.argv[2]), "table2": int(sys.argv[3])}
for k, n in want.items():
    got = len(r.get(k, []))
    if got != n:
        sys.exit(f"GetResults: {k} has {got} rows, the job implies {n}")
tables = {k: r.get(k, []) for k in want}
local = hashlib.sha256(json.dumps(tables, sort_keys=True, separators=(",", ":")).encode()).hexdigest()
server = r.get("resultsDigest") or r.get("results_digest")
print(server if server else local)
' "$3" "$4" "$5" <<<"$out" || die "results of $2 are not what the job implies"
}

# expected_rows FILE: "table1 figure2 table2" row counts implied by a SubmitJob request file:
# one Table 1 row and one Figure 2 curve per (preset, skill, init), one Table 2 row per
# (setting, init); inits are the MAML variants plus the pre-trained baseline.
expected_rows() {
  python3 -c '
import json, sys
s = json.load(open(sys.argv[1]))["spec"]
inits = len(s["variants"]) + 1
t1 = len(s.get("table1_presets", [])) * len(s["skills"]) * inits
t2 = len(s.get("table2_presets", [])) * inits
print(t1, t1, t2)
' "$1"
}

# host_shm_snapshot [PROJECT]: what the containers could have left on the host: files of the
# image's user (uid 10001) in /dev/shm and /tmp/iceoryx2, and tmpfs mounts of the project's
# docker volumes. Only the containers' uid counts: other programs on the host (another
# developer's iceoryx2 bench, say) create and remove files there at any time.
host_shm_snapshot() {
  local project="${1:-}" d
  { for d in /dev/shm /tmp/iceoryx2; do
      [ -d "$d" ] && find "$d" -mindepth 1 -maxdepth 1 -uid 10001 -printf "$d/%f\n"
    done
    if [ -n "$project" ]; then
      awk -v p="/volumes/${project}_" '$3 == "tmpfs" && index($2, p) {print "mount " $2}' /proc/mounts
    fi
  } | sort
}
