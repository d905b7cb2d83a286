#!/usr/bin/env bash
# Fault drills against the real binary (nothing wrong may be reported as success): the ones
# that need a real file system or descriptor limit and so cannot run in `cargo test`:
#   disk    a full tmpfs under the coordinator's data dir, freed again: the service stays up,
#           no job fails, and every job succeeds once there is space;
#   paging  6,000 submissions, then ListJobs paged to the end: every job exactly once and
#           every page under the 4 MiB client limit;
#   flood   300 idle TCP connections under `ulimit -n 256`: the API still answers and the
#           running job still succeeds;
#   poison  jobs that would exhaust memory, never finish or fail late (a 10^8-unit layer,
#           10^9 epochs, 2,000 layers, a friction under MuJoCo's minimum, a torso of 1e-300,
#           no name) are refused at submit naming the field, the coordinator stays up, and a
#           queued job is cancelled offline with `metahrl coordinator --cancel`;
#   preface 300 connections from ten addresses that send the HTTP/2 preface, sit idle and
#           reconnect as soon as they are closed (and 64 unfinished requests from eight on the
#           metrics port) against a coordinator under `ulimit -n 256`: ListJobs and `/healthz`
#           answer within a second throughout, and the running job succeeds;
#   churn   300 WatchJob streams opened and dropped mid-stream while a job runs: the job
#           succeeds and the coordinator holds no more descriptors than before;
#   idle    128 connections from four addresses that each make one call (authenticated: the
#           drills run without a token, so every call passes the check) and then sit idle,
#           every place under `ulimit -n 256`: ListJobs from a new client answers within a
#           second throughout.
# The floods come from 127.0.0.2 and up, the clients they must not lock out from 127.0.0.1:
# connections are capped per address, and a client sharing an address with a flood shares
# its cap.
# Usage: deploy/drills.sh [disk|paging|flood|poison|preface|churn|idle ...]   (default: all seven)
# Needs root (to mount the tmpfs); without it the script FAILS: a drill that cannot run must
# not look like one that passed.
set -euo pipefail
source "$(dirname "$0")/lib.sh"

[ "$(id -u)" = 0 ] || die "needs root, to mount a tmpfs for the full-disk drill (run as root, as CI does)"
find_grpcurl
BIN="${METAHRL_BIN:-$repo_root/target/release/metahrl}"
[ -x "$BIN" ] || die "$BIN is missing: cargo build --release first"
command -v python3 >/dev/null || die "python3 is needed to shape the job bodies"

WORK="$(mktemp -d /tmp/metahrl-drills.XXXXXX)"
COORD_PID=""
FLOOD_PID=""
cleanup() {
  [ -n "$FLOOD_PID" ] && kill "$FLOOD_PID" 2>/dev/null
  [ -n "$COORD_PID" ] && kill "$COORD_PID" 2>/dev/null && wait "$COORD_PID" 2>/dev/null
  mountpoint -q "$WORK/disk" 2>/dev/null && umount "$WORK/disk"
  # The coordinator's log outlives the work dir, for the post-mortem of a failed drill.
  cp "$WORK/coordinator.log" /tmp/metahrl-drills-coordinator.log 2>/dev/null || true
  rm -rf "$WORK"
}
trap cleanup EXIT

# A tiny.json-sized job, smaller still (one iteration per stage but $2 meta-iterations,
# default 1), so that a drill runs in seconds; $1 is the seed, so that jobs differ.
job_body() {
  python3 - "$repo_root/examples/tiny.json" "$1" "${2:-1}" <<'EOF'
import json, sys
body = json.load(open(sys.argv[1]))
spec = body["spec"]
spec["seed"] = int(sys.argv[2])
spec["budget"].update(meta_iterations=int(sys.argv[3]), meta_test_updates=1, master_iterations=1, eval_episodes=2,
                      meta_test_eval_episodes=2)
print(json.dumps(body))
EOF
}

# start_coordinator DATA_DIR PORT [extra config JSON fields]: a coordinator training in-process.
# The drills' ports (20391-20398) lie below Linux's ephemeral range (32768-60999 by default): a
# port inside it can be held, as the local end of an outgoing connection, by any client on the
# host, and the coordinator's bind then fails however free the port looked a moment before.
start_coordinator() {
  local data="$1" port="$2" extra="${3:-}"
  ADDR="127.0.0.1:$port"
  # Another process's coordinator on the port would answer the health check for ours.
  if (exec 3<>"/dev/tcp/127.0.0.1/$port") 2>/dev/null; then die "port $port is already in use"; fi
  echo "{\"listen\": \"$ADDR\", \"data_dir\": \"$data\", \"no_auth\": true${extra:+, $extra}}" >"$WORK/config.json"
  # COORD_NOFILE: the coordinator's own descriptor limit, leaving the drill's clients theirs.
  (
    if [ -n "${COORD_NOFILE:-}" ]; then ulimit -n "$COORD_NOFILE"; fi
    exec "$BIN" coordinator --config "$WORK/config.json" --local-workers 1
  ) >>"$WORK/coordinator.log" 2>&1 &
  COORD_PID=$!
  for _ in $(seq 100); do
    "$BIN" health --addr "http://$ADDR" >/dev/null 2>&1 && return 0
    kill -0 "$COORD_PID" 2>/dev/null || die "the coordinator exited at start: $(tail -n 5 "$WORK/coordinator.log")"
    sleep 0.1
  done
  die "the coordinator did not become SERVING on $ADDR"
}

stop_coordinator() {
  # Whether the kill or the wait fails (it already exited), the coordinator is gone.
  # shellcheck disable=SC2015
  kill "$COORD_PID" && wait "$COORD_PID" 2>/dev/null || true
  COORD_PID=""
}

rpc() { "$GRPCURL" -plaintext -max-msg-sz 4194304 -d "$2" "$ADDR" "metahrl.v1.Coordinator/$1"; }
submit() { rpc SubmitJob "$(job_body "$1" "${2:-1}")" | python3 -c 'import json,sys; print(json.load(sys.stdin)["jobId"])'; }
status_of() { rpc GetJob "{\"job_id\": \"$1\"}" | python3 -c 'import json,sys; print(json.load(sys.stdin)["status"])'; }

# wait_all_succeeded SECONDS ID...: every job ends succeeded; any other end fails the drill.
wait_all_succeeded() {
  local limit="$1"; shift
  local until=$((SECONDS + limit)) id s
  for id in "$@"; do
    while :; do
      s="$(status_of "$id" || echo unreachable)"
      case "$s" in
        succeeded) break ;;
        queued | running | unreachable) ;;
        *) die "$id ended $s: $(rpc GetJob "{\"job_id\": \"$id\"}" | grep -i error || true)" ;;
      esac
      [ "$SECONDS" -lt "$until" ] || die "$id is still $s after ${limit}s"
      sleep 1
    done
  done
}

drill_disk() {
  log "disk: a 48 MiB tmpfs as the data dir"
  mkdir -p "$WORK/disk"
  mount -t tmpfs -o size=48m tmpfs "$WORK/disk"
  start_coordinator "$WORK/disk/data" 20391
  # The first job trains long enough (40 meta-iterations per skill) to be mid-unit, writing
  # progress rows and checkpoints, when the disk fills; the two behind it wait in the queue.
  local ids=() i
  ids+=("$(submit 1 40)")
  for i in 2 3; do ids+=("$(submit "$i")"); done
  sleep 3
  log "disk: submitted ${ids[*]}; filling the disk"
  dd if=/dev/zero of="$WORK/disk/fill" bs=1M status=none 2>/dev/null || true
  [ "$(df --output=avail "$WORK/disk" | tail -n 1 | tr -d ' ')" -lt 1024 ] || die "the tmpfs did not fill"
  # Long enough for the running unit to hit ENOSPC and for the queue to be tempted.
  sleep 15
  kill -0 "$COORD_PID" 2>/dev/null || die "the coordinator died on the full disk: $(tail -n 5 "$WORK/coordinator.log")"
  "$BIN" health --addr "http://$ADDR" >/dev/null || die "the coordinator is not SERVING on the full disk"
  for i in "${ids[@]}"; do
    s="$(status_of "$i")"
    [ "$s" != failed ] || die "$i failed while the disk was full: $(rpc GetJob "{\"job_id\": \"$i\"}" | grep -i error)"
  done
  grep -q "No space left on device" "$WORK/coordinator.log" || die "the disk never filled up for the coordinator"
  log "disk: freeing the disk"
  rm -f "$WORK/disk/fill"
  local freed=$SECONDS extra
  # Recovered = a write goes through again: a new job is accepted.
  until extra="$(submit 9 2>/dev/null)"; do
    [ $((SECONDS - freed)) -lt 60 ] || die "SubmitJob still fails 60 s after the disk was freed"
    sleep 0.2
  done
  log "disk: writes work again $((SECONDS - freed)) s after the disk was freed"
  wait_all_succeeded 600 "${ids[@]}" "$extra"
  log "disk: all $((${#ids[@]} + 1)) jobs succeeded $((SECONDS - freed)) s after the disk was freed"
  if find "$WORK/disk/data/scratch" -maxdepth 1 -name 'ckpt-*' 2>/dev/null | grep -q .; then
    die "scratch/ckpt-* leftovers remain: $(ls "$WORK/disk/data/scratch")"
  fi
  stop_coordinator
  umount "$WORK/disk"
}

drill_paging() {
  local n=6000
  log "paging: $n submissions"
  start_coordinator "$WORK/paging" 20392 "\"max_queued_jobs\": 7000"
  local body
  body="$(job_body 1)"
  seq "$n" | xargs -P 8 -I{} "$GRPCURL" -plaintext -d "$body" "$ADDR" metahrl.v1.Coordinator/SubmitJob >/dev/null ||
    die "a submission failed"
  local token="" pages=0 seen="$WORK/seen"
  : >"$seen"
  while :; do
    rpc ListJobs "{\"page_size\": 150, \"page_token\": \"$token\"}" >"$WORK/page.json"
    [ "$(stat -c %s "$WORK/page.json")" -lt 4194304 ] || die "a ListJobs page is over 4 MiB"
    token="$(python3 - "$WORK/page.json" "$seen" <<'EOF'
import json, sys
page = json.load(open(sys.argv[1]))
with open(sys.argv[2], "a") as seen:
    for job in page.get("jobs", []):
        seen.write(job["jobId"] + "\n")
print(page.get("nextPageToken", ""))
EOF
)"
    pages=$((pages + 1))
    [ -n "$token" ] || break
    [ "$pages" -le $((n / 100)) ] || die "ListJobs does not end after $pages pages"
  done
  local total unique
  total="$(wc -l <"$seen")"
  unique="$(sort -u "$seen" | wc -l)"
  # shellcheck disable=SC2015 # both tests hold, or die
  [ "$total" = "$n" ] && [ "$unique" = "$n" ] || die "paged $total ids ($unique distinct), want $n"
  log "paging: $n jobs in $pages pages, each exactly once"
  stop_coordinator
}

drill_flood() {
  log "flood: 300 idle connections under ulimit -n 256"
  (
    # The subshell's coordinator is not the outer cleanup's to stop.
    trap 'if [ -n "$COORD_PID" ]; then kill "$COORD_PID" 2>/dev/null || true; fi
          if [ -n "${flood:-}" ]; then kill "$flood" 2>/dev/null || true; fi' EXIT
    ulimit -n 256
    # No max_connections: the default follows the descriptor limit (half of it, 128 here),
    # so the job keeps descriptors for its files without the operator's help.
    start_coordinator "$WORK/flood" 20393
    id="$(submit 3)"
    python3 - "$ADDR" <<'EOF' &
import socket, sys, time
host, port = sys.argv[1].rsplit(":", 1)
held = []
for _ in range(300):
    try:
        # From 127.0.0.2, as every flood here (see the header).
        held.append(socket.create_connection((host, int(port)), timeout=5, source_address=("127.0.0.2", 0)))
    except OSError:
        pass
time.sleep(60)
EOF
    flood=$!
    sleep 2
    for _ in 1 2 3; do
      timeout 30 "$GRPCURL" -plaintext -d '{}' "$ADDR" metahrl.v1.Coordinator/ListJobs >/dev/null ||
        die "ListJobs did not answer under the idle flood"
    done
    wait_all_succeeded 300 "$id"
    kill "$flood" 2>/dev/null || true
    if grep -q "Too many open files" "$WORK/coordinator.log"; then die "the coordinator ran out of descriptors"; fi
    stop_coordinator
  )
  log "flood: the API answered and the job succeeded"
}

drill_poison() {
  log "poison: jobs that would take the service down, refused at submit"
  start_coordinator "$WORK/poison" 20394
  local body field out
  for case in 'hyper|{"maml": {"hidden": [100000000]}}|hyperparameters.maml.hidden[0]' \
    'hyper|{"maml": {"hidden": [64, 64, 64, 64, 64, 64, 64, 64, 64]}}|hyperparameters.maml.hidden' \
    'hyper|{"skill_ppo": {"update_epochs": 1000000000}}|hyperparameters.skill_ppo.update_epochs' \
    'hyper|{"maml": {"outer_steps": 1000000000000}}|hyperparameters.maml.outer_steps' \
    'hyper|{"maml": {"hidden": [4096, 4096, 4096, 4096]}}|hyperparameters.maml.hidden' \
    'table1|{"name": "slippery", "friction": [5e-324, 1], "torso_scale": 1, "ankle_scale": [1, 1, 1, 1]}|table1_presets[1].friction[0]' \
    'table1|{"name": "no_torso", "friction": [1, 1], "torso_scale": 1e-300, "ankle_scale": [1, 1, 1, 1]}|table1_presets[1].torso_scale' \
    'name||name'; do
    IFS='|' read -r kind value field <<<"$case"
    body="$(job_body 1 | python3 -c '
import json, sys
kind, value = sys.argv[1], sys.argv[2]
body = json.load(sys.stdin)
if kind == "hyper": body["spec"]["hyperparameters"] = json.loads(value)
if kind == "table1": body["spec"]["table1_presets"].append(json.loads(value))
if kind == "name": body["spec"]["name"] = ""
print(json.dumps(body))' "$kind" "$value")"
    if out="$(rpc SubmitJob "$body" 2>&1)"; then die "poison: accepted a job with $field: $out"; fi
    grep -q "Code: InvalidArgument" <<<"$out" || die "poison: $field was not InvalidArgument: $out"
    grep -qF "Message: $field:" <<<"$out" || die "poison: the refusal does not name $field: $out"
  done
  kill -0 "$COORD_PID" 2>/dev/null || die "poison: the coordinator died"
  "$BIN" health --addr "http://$ADDR" >/dev/null || die "poison: the coordinator is not SERVING"
  [ "$(rpc ListJobs '{}' | python3 -c 'import json,sys; print(len(json.load(sys.stdin).get("jobs", [])))')" = 0 ] ||
    die "poison: a refused job was created"
  # What slips through is cancelled offline: a queued job, with the coordinator stopped.
  local id
  id="$(submit 5 40)"
  stop_coordinator
  "$BIN" coordinator --data-dir "$WORK/poison" --cancel "$id" | grep -q "$id cancelled" ||
    die "poison: the offline cancel did not cancel $id"
  start_coordinator "$WORK/poison" 20394
  [ "$(status_of "$id")" = cancelled ] || die "poison: $id is $(status_of "$id") after the offline cancel"
  stop_coordinator
  log "poison: every poison job refused by field; the offline cancel holds"
}

# healthz HOST:PORT: /healthz answers 200 within a second.
healthz() {
  python3 - "$1" <<'EOF'
import socket, sys
host, port = sys.argv[1].rsplit(":", 1)
with socket.create_connection((host, int(port)), timeout=1) as s:
    s.settimeout(1)
    s.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n")
    reply = b""
    while chunk := s.recv(4096):
        reply += chunk
sys.exit(0 if reply.startswith(b"HTTP/1.1 200") else 1)
EOF
}

drill_preface() {
  log "preface: 300 idle HTTP/2 connections from 10 addresses, reconnecting at once, under ulimit -n 256"
  local metrics=127.0.0.1:20396 ready="$WORK/preface.ready" id i
  # No max_connections: the default follows the descriptor limit (128 here).
  COORD_NOFILE=256 start_coordinator "$WORK/preface" 20395 "\"metrics_listen\": \"$metrics\""
  id="$(submit 4 20)"
  python3 - "$ADDR" "$metrics" "$ready" <<'EOF' &
import socket, sys, threading, time
api, metrics, ready = sys.argv[1:4]
def addr(a):
    host, port = a.rsplit(":", 1)
    return host, int(port)
# From 127.0.0.2 to 127.0.0.11, the clients the flood must not lock out (grpcurl, /healthz)
# from 127.0.0.1: thirty connections from each of ten addresses stay under the per-address
# cap (32), so only the connection bound stands between the flood and the job API. Each
# connection sends its opening and then nothing, and reconnects as soon as it is closed.
def flood(target, source, opening):
    while True:
        try:
            with socket.create_connection(addr(target), timeout=5, source_address=(source, 0)) as s:
                s.settimeout(None)
                s.sendall(opening)
                while s.recv(4096):
                    pass
        except OSError:
            time.sleep(0.001)
preface = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n"
unfinished = b"GET /healthz HTTP/1.1\r\nHost: x\r\n"
for i in range(300):
    threading.Thread(target=flood, args=(api, f"127.0.0.{2 + i % 10}", preface), daemon=True).start()
# And 64 requests from eight addresses on the metrics port that never finish their headers.
for i in range(64):
    threading.Thread(target=flood, args=(metrics, f"127.0.0.{2 + i % 8}", unfinished), daemon=True).start()
time.sleep(2)
open(ready, "w").close()
time.sleep(120)
EOF
  FLOOD_PID=$!
  for _ in $(seq 100); do [ -e "$ready" ] && break; sleep 0.1; done
  [ -e "$ready" ] || die "preface: the flood did not connect"
  for i in $(seq 15); do
    "$GRPCURL" -plaintext -max-time 1 -d '{}' "$ADDR" metahrl.v1.Coordinator/ListJobs >/dev/null ||
      die "preface: ListJobs did not answer within a second under the flood (try $i)"
    healthz "$metrics" || die "preface: /healthz did not answer within a second under the flood (try $i)"
    sleep 1
  done
  wait_all_succeeded 300 "$id"
  kill "$FLOOD_PID" 2>/dev/null || true
  wait "$FLOOD_PID" 2>/dev/null || true
  FLOOD_PID=""
  if grep -q "Too many open files" "$WORK/coordinator.log"; then die "preface: the coordinator ran out of descriptors"; fi
  stop_coordinator
  log "preface: ListJobs and /healthz answered within a second throughout; the job succeeded"
}

drill_churn() {
  log "churn: 300 WatchJob streams opened and dropped while a job runs"
  start_coordinator "$WORK/churn" 20397
  local id before after
  id="$(submit 6 20)"
  before="$(find "/proc/$COORD_PID/fd" -mindepth 1 -maxdepth 1 | wc -l)"
  # Each watcher is killed mid-stream, as a client that goes away without a word.
  seq 300 | xargs -P 8 -I{} timeout 0.5 "$GRPCURL" -plaintext -d "{\"job_id\": \"$id\"}" "$ADDR" \
    metahrl.v1.Coordinator/WatchJob >/dev/null 2>&1 || true
  kill -0 "$COORD_PID" 2>/dev/null || die "churn: the coordinator died"
  rpc GetJob "{\"job_id\": \"$id\"}" >/dev/null || die "churn: GetJob failed after the churn"
  wait_all_succeeded 300 "$id"
  # The dropped streams' connections are closed by now (HTTP/2 resets, TCP FINs).
  sleep 2
  after="$(find "/proc/$COORD_PID/fd" -mindepth 1 -maxdepth 1 | wc -l)"
  [ "$after" -le $((before + 8)) ] || die "churn: $before descriptors before the churn, $after after"
  stop_coordinator
  log "churn: the job succeeded; descriptors $before before, $after after"
}

drill_idle() {
  log "idle: 128 connections that made one call each and sit idle, under ulimit -n 256"
  local ready="$WORK/idle.ready" i
  # No max_connections: the default follows the descriptor limit (128 here).
  COORD_NOFILE=256 start_coordinator "$WORK/idle" 20398
  # Raw HTTP/2, as no HTTP/2 library is assumed: per connection the preface, SETTINGS, one
  # ListJobs (HPACK literals without indexing or Huffman) and its answer, then nothing.
  python3 - "$ADDR" "$ready" <<'EOF' &
import socket, struct, sys, time
api, ready = sys.argv[1:3]
host, port = api.rsplit(":", 1)
def frame(kind, flags, stream, payload=b""):
    return struct.pack(">I", len(payload))[1:] + bytes([kind, flags]) + struct.pack(">I", stream) + payload
def literal(name, value):
    return b"\x00" + bytes([len(name)]) + name + bytes([len(value)]) + value
headers = b"".join(literal(n, v) for n, v in [
    (b":method", b"POST"), (b":scheme", b"http"), (b":path", b"/metahrl.v1.Coordinator/ListJobs"),
    (b":authority", api.encode()), (b"content-type", b"application/grpc"), (b"te", b"trailers")])
def read_exact(s, n):
    out = b""
    while len(out) < n:
        chunk = s.recv(n - len(out))
        if not chunk:
            raise OSError("closed by the server before its answer")
        out += chunk
    return out
def one_call(s):
    s.sendall(b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n" + frame(4, 0, 0)
              + frame(1, 4, 1, headers) + frame(0, 1, 1, b"\x00" * 5))
    while True:  # until the HEADERS that end stream 1 (the trailers, or a trailers-only answer)
        head = read_exact(s, 9)
        length, kind, flags = int.from_bytes(head[:3], "big"), head[3], head[4]
        stream = int.from_bytes(head[5:], "big") & 0x7FFFFFFF
        read_exact(s, length)
        if kind == 4 and not flags & 1:
            s.sendall(frame(4, 1, 0))  # SETTINGS ACK
        if kind == 1 and stream == 1 and flags & 1:
            return
held = []
for i in range(128):
    # From four addresses other than grpcurl's, 32 each: an address holds at most its cap of
    # connections (32), made calls or not, so one address could not hold every place.
    s = socket.create_connection((host, int(port)), timeout=10, source_address=(f"127.0.0.{2 + i % 4}", 0))
    one_call(s)
    held.append(s)
open(ready, "w").close()
time.sleep(120)
EOF
  FLOOD_PID=$!
  for _ in $(seq 300); do [ -e "$ready" ] && break; kill -0 "$FLOOD_PID" 2>/dev/null || break; sleep 0.1; done
  [ -e "$ready" ] || die "idle: the flood did not make its calls"
  for i in $(seq 5); do
    "$GRPCURL" -plaintext -max-time 1 -d '{}' "$ADDR" metahrl.v1.Coordinator/ListJobs >/dev/null ||
      die "idle: ListJobs did not answer within a second behind the idle connections (try $i)"
    sleep 0.5
  done
  kill "$FLOOD_PID" 2>/dev/null || true
  wait "$FLOOD_PID" 2>/dev/null || true
  FLOOD_PID=""
  stop_coordinator
  log "idle: ListJobs answered within a second behind 128 idle connections that had made a call"
}

drills=("$@")
[ ${#drills[@]} -gt 0 ] || drills=(disk paging flood poison preface churn idle)
for d in "${drills[@]}"; do
  case "$d" in
    disk) drill_disk ;;
    paging) drill_paging ;;
    flood) drill_flood ;;
    poison) drill_poison ;;
    preface) drill_preface ;;
    churn) drill_churn ;;
    idle) drill_idle ;;
    *) die "unknown drill $d (disk, paging, flood, poison, preface, churn, idle)" ;;
  esac
done
log "all drills passed: ${drills[*]}"
