#!/usr/bin/env bash
# The compose deployment's end-to-end test. Skips, with the reason, when no Docker engine
# answers; otherwise:
#   1. builds the images (deploy/build-images.sh) and checks that the root docker-compose.yml
#      gives the same configuration as deploy/docker-compose.yml with deploy/tensorboard.yml,
#      and that both files address one compose project (the .env files' COMPOSE_PROJECT_NAME);
#   2. run "calm": compose up (2 actors, gRPC), `grpcurl list`, the tiny job (tiny-job.json) to
#      the end through the terminal client as docs/deploy.md says (`metahrl job submit`, `watch`, whose
#      exit status must be 0, `results --json`, whose digest must be GetResults', and `fetch`,
#      whose directory must equal the volume's byte for byte), then a second job cancelled
#      (`watch` exits 3) and `list` showing both; its result digest;
#   3. run "faults": the same job and seed on a fresh project (1 actor, iceoryx2), scaled to 4
#      actors while it runs, one actor SIGKILLed (`docker kill`) mid-job, the learner container
#      restarted (stop + start) mid-unit: it must exit 0 on SIGTERM within its grace period, and
#      the unit must resume from its checkpoint (the learner logs resumed=true and the unit's
#      iteration never falls below the checkpoint); the job must finish with the same digest
#      as "calm";
#   4. run "scaled": the same job on a fresh project with `--scale learner=2 --scale actor=4`
#      (iceoryx2: both learners share the host's shared memory with every actor): once two
#      units run at the same time on different learners, one learner is SIGKILLed (`docker
#      kill`); its unit must go again, from its checkpoint, to the other learner (the
#      coordinator logs the assignment), every actor must have registered with both learners,
#      and the job must finish with the same digest as "calm". Two units at once needs the
#      coordinator's concurrent pipeline: without it the test kills the busy learner in a skills
#      unit past its first checkpoint instead, checks the rest, and fails at the end saying so;
#   5. after each run: every actor registered with the transport asked for, the report is in
#      the coordinator's volume; SIGTERM stop (every container exits 0 within its grace
#      period), then `down -v`, and no container, volume, network, /dev/shm or iceoryx2 file of
#      the project is left.
# Prints wall times and digests, a JSON summary, and a closing "N passed, M failed" line; exits
# non-zero on any failure.
#
# Environment: METAHRL_TEST_JOB (request file, default deploy/tiny-job.json),
# METAHRL_TEST_JOB_TIMEOUT (seconds per job, default 1800: a liveness bound, not a speed check), METAHRL_TEST_KEEP=1 (leave a failed
# run's containers up for inspection).
set -euo pipefail
# shellcheck source=deploy/lib.sh
source "$(dirname "${BASH_SOURCE[0]}")/lib.sh"

# die, remembering why: on_exit prints the services' logs after it, and a CI excerpt shows only
# the end, so the closing line repeats the reason. (A die inside $(...) cannot set it; its
# message is still on stderr above the logs.)
fail_reason=""
die() { fail_reason="$*"; echo "[$script_name] FAIL: $*" >&2; exit 1; }

skip_without_docker
find_compose
find_grpcurl
find_client

JOB_FILE="${METAHRL_TEST_JOB:-$deploy_dir/tiny-job.json}"
JOB_TIMEOUT="${METAHRL_TEST_JOB_TIMEOUT:-1800}"
CHECKPOINT_EVERY="$(python3 -c 'import json,sys; print(json.load(open(sys.argv[1]))["spec"]["budget"]["checkpoint_every"])' "$JOB_FILE")"
run_id="$(date +%s)-$$"
started=$SECONDS
passed=0
live_projects=()
summary_runs=()

pass() { passed=$((passed + 1)); log "ok: $*"; }
# soft_fail: a failed check after which the run can still go on and tell more (the digests);
# the script fails at the end.
soft_failures=()
soft_fail() { soft_failures+=("$*"); log "FAILED (the run goes on): $*"; }

on_exit() {
  local rc=$? p
  for p in "${live_projects[@]}"; do
    [ -n "$p" ] || continue
    if [ "$rc" != 0 ]; then
      log "logs of $p (last 40 lines per service):"
      compose "$p" logs --no-color --tail=40 >&2 2>/dev/null || true
      if [ "${METAHRL_TEST_KEEP:-0}" = 1 ]; then
        log "METAHRL_TEST_KEEP=1: leaving $p up; remove it with: ${COMPOSE[*]} -f deploy/docker-compose.yml -p $p down -v"
        continue
      fi
    fi
    compose "$p" down -v --remove-orphans -t 30 >/dev/null 2>&1 || true
  done
  if [ "$rc" != 0 ]; then
    echo "deploy-test: $passed passed, 1 failed${fail_reason:+: $fail_reason}"
  fi
}
trap on_exit EXIT

# --- 1. images and compose files ------------------------------------------------------------
bash "$deploy_dir/build-images.sh"
ensure_env_file
pass "images built"

# A fresh clone has no .env: both compose files must stop at once, naming the one command to
# run first (an empty --env-file stands in for the missing .env).
no_env="$(mktemp)"
for f in "$repo_root/docker-compose.yml" "$deploy_dir/docker-compose.yml"; do
  out="$(cd "$(dirname "$f")" && env -u METAHRL_ENV_FILE "${COMPOSE[@]}" -f "$f" --env-file "$no_env" config 2>&1)" \
    && { rm -f "$no_env"; die "${f#"$repo_root/"} parses without METAHRL_ENV_FILE; it must fail naming build-images.sh"; }
  grep -q "bash deploy/build-images.sh" <<<"$out" \
    || { rm -f "$no_env"; die "${f#"$repo_root/"} without .env fails without naming build-images.sh: $out"; }
done
rm -f "$no_env"
pass "without .env compose says to run bash deploy/build-images.sh first"

# One project name for both renderings: Compose v2 prints it (and volume names made from it),
# and the root's own comes from .env, checked below.
root_cfg="$(cd "$repo_root" && "${COMPOSE[@]}" -p metahrl-test-config config 2>&1 | sort)" || die "the root docker-compose.yml does not parse: $root_cfg"
deploy_cfg="$("${COMPOSE[@]}" -f "$deploy_dir/docker-compose.yml" -f "$deploy_dir/tensorboard.yml" -p metahrl-test-config config 2>&1 | sort)" \
  || die "deploy/docker-compose.yml with deploy/tensorboard.yml does not parse: $deploy_cfg"
[ "$root_cfg" = "$deploy_cfg" ] \
  || die "the root docker-compose.yml and deploy/docker-compose.yml + deploy/tensorboard.yml differ: $(diff <(echo "$root_cfg") <(echo "$deploy_cfg") | head -20)"
pass "root docker-compose.yml = deploy/docker-compose.yml + deploy/tensorboard.yml"

# `docker-compose up` at the root and `docker-compose -f deploy/docker-compose.yml ...` must be
# one project (else docs/deploy.md's `ps`, `docker cp` and scale commands reach another network):
# both .env files name it. Then, unless a deployment of that name is on this host (never
# touched here), containers created from the root are seen through deploy/'s file.
project_of() { sed -n 's/^COMPOSE_PROJECT_NAME=//p' "$1" | tail -n 1; }
root_project="$(project_of "$repo_root/.env")"
[ -n "$root_project" ] || die ".env has no COMPOSE_PROJECT_NAME= line (deploy/build-images.sh writes it)"
[ "$root_project" = "$(project_of "$deploy_dir/.env")" ] \
  || die "the .env files name two compose projects: .env $root_project, deploy/.env $(project_of "$deploy_dir/.env")"
if [ -n "$(docker ps -aq --filter "label=com.docker.compose.project=$root_project")$(docker volume ls -q --filter "label=com.docker.compose.project=$root_project")$(docker network ls -q --filter "label=com.docker.compose.project=$root_project")" ]; then
  log "not checked live: project $root_project exists on this host (a deployment); both .env files name it"
else
  live_projects+=("$root_project")
  out="$(cd "$repo_root" && env -u COMPOSE_PROJECT_NAME "${COMPOSE[@]}" up --no-start coordinator 2>&1)" \
    || die "compose up --no-start at the repository root failed: $out"
  created="$(cd "$repo_root" && env -u COMPOSE_PROJECT_NAME "${COMPOSE[@]}" ps -q coordinator)"
  seen="$(cd "$repo_root" && env -u COMPOSE_PROJECT_NAME "${COMPOSE[@]}" -f deploy/docker-compose.yml ps -q coordinator)"
  # shellcheck disable=SC2015 # both tests hold, or die
  [ -n "$created" ] && [ "$created" = "$seen" ] \
    || die "a coordinator created from the root docker-compose.yml ($created) is not the one -f deploy/docker-compose.yml sees (${seen:-none})"
  compose "$root_project" down -v --remove-orphans >/dev/null 2>&1 || die "compose down -v of $root_project failed"
  live_projects=("${live_projects[@]/$root_project}")
  pass "root docker-compose.yml and -f deploy/docker-compose.yml address one project, $root_project"
fi

# The same file as `docker stack deploy` reads it: the stack loader is another implementation
# of the Compose format (it once opened a file named after the fresh-clone message), so its
# rendering must be compose's, up to how each spells the same thing. Its own keys (deploy,
# host-mode ports) come from stack.yml, which must render too. Tokens stay out of the output.
if docker stack config --help >/dev/null 2>&1; then
  no_env_out="$(cd "$deploy_dir" && env -u METAHRL_ENV_FILE docker stack config -c docker-compose.yml 2>&1)" \
    && die "docker stack config reads deploy/docker-compose.yml without METAHRL_ENV_FILE; it must fail naming build-images.sh"
  grep -q "bash deploy/build-images.sh" <<<"$no_env_out" \
    || die "docker stack config without METAHRL_ENV_FILE fails without naming build-images.sh: $no_env_out"
  stack_cfg="$(METAHRL_ENV_FILE=metahrl.env docker stack config -c "$deploy_dir/docker-compose.yml" 2>/dev/null)" \
    || die "docker stack config cannot read deploy/docker-compose.yml: $(METAHRL_ENV_FILE=metahrl.env docker stack config -c "$deploy_dir/docker-compose.yml" 2>&1 >/dev/null | grep -v level=warning)"
  METAHRL_ENV_FILE=metahrl.env docker stack config -c "$deploy_dir/docker-compose.yml" -c "$deploy_dir/stack.yml" >/dev/null 2>&1 \
    || die "docker stack config cannot read docker-compose.yml with stack.yml: $(METAHRL_ENV_FILE=metahrl.env docker stack config -c "$deploy_dir/docker-compose.yml" -c "$deploy_dir/stack.yml" 2>&1 >/dev/null | grep -v level=warning)"
  # normal_form: every service as both loaders agree to spell it: `$$` unescaped (Compose 1.29
  # keeps the escape in its output), volumes and ports in one syntax, the host address of a
  # port dropped (a stack cannot bind one, see stack.yml); build and env_file left out (a stack
  # ignores build; both inline env_file into environment).
  normal_form() {
    python3 -c '
import json, re, sys, yaml
def unescape(v):
    if isinstance(v, str): return v.replace("$$", "$")
    if isinstance(v, list): return [unescape(x) for x in v]
    if isinstance(v, dict): return {k: unescape(x) for k, x in v.items()}
    return v
def volume(v):
    if isinstance(v, dict):
        return [v.get("source"), v["target"], bool(v.get("read_only"))]
    src, dst, *mode = v.split(":")
    return [src, dst, mode == ["ro"]]
def port(p):
    if isinstance(p, dict):
        return [str(p.get("published", "")), int(p["target"]), p.get("protocol", "tcp")]
    m = re.fullmatch(r"(?:(?:[^:]*):)?([0-9]*):([0-9]+)(?:/(\w+))?", p)
    return [m.group(1), int(m.group(2)), m.group(3) or "tcp"]
cfg = yaml.safe_load(sys.stdin)
out = {}
for name, svc in cfg["services"].items():
    svc = {k: unescape(v) for k, v in svc.items() if k not in ("build", "env_file")}
    svc["volumes"] = sorted(volume(v) for v in svc.get("volumes", []))
    svc["ports"] = sorted(port(p) for p in svc.get("ports", []))
    out[name] = svc
print(json.dumps(out, indent=1, sort_keys=True))
' | sed -E 's/[0-9a-f]{64}/<token>/g'
  }
  compose_nf="$(compose metahrl-test-config config 2>/dev/null | normal_form)" || die "could not read compose's rendering"
  stack_nf="$(normal_form <<<"$stack_cfg")" || die "could not read the stack's rendering"
  [ "$compose_nf" = "$stack_nf" ] \
    || die "docker stack config and compose render deploy/docker-compose.yml differently: $(diff <(echo "$compose_nf") <(echo "$stack_nf") | head -20)"
  pass "docker stack config = compose config for deploy/docker-compose.yml (and stack.yml renders)"
else
  log "not checked: this docker CLI has no \`docker stack config\` (20.10+); deploy/swarm-test.sh deploys the stack instead"
fi

read -r rows_t1 rows_f2 rows_t2 < <(expected_rows "$JOB_FILE")
shm_before="$(host_shm_snapshot)"
use_free_ports

# container_exit_codes PROJECT: "name exitcode" for every container of the project.
container_exit_codes() {
  local c
  for c in $(compose "$1" ps -q); do
    docker inspect -f '{{.Name}} {{.State.Status}} {{.State.ExitCode}}' "$c"
  done
}

# stop_and_clean PROJECT SKIP_CONTAINER: SIGTERM stop, every container exits 0; then down -v
# and nothing of the project left on the host.
stop_and_clean() {
  local p="$1" skip="${2:-}" t name status code
  t=$SECONDS
  compose "$p" stop >/dev/null 2>&1 || die "compose stop failed for $p"
  while read -r name status code; do
    [ -n "$name" ] || continue
    [ "$name" = "/$skip" ] && continue
    # shellcheck disable=SC2015 # both tests hold, or die
    [ "$status" = exited ] && [ "$code" = 0 ] \
      || die "$name did not stop cleanly on SIGTERM: $status, exit code $code (137 = killed after the grace period)"
  done < <(container_exit_codes "$p")
  pass "$p: every container exited 0 on SIGTERM ($((SECONDS - t)) s)"

  compose "$p" down -v --remove-orphans >/dev/null 2>&1 || die "compose down -v failed for $p"
  local left
  left="$(docker ps -aq --filter "label=com.docker.compose.project=$p")"
  [ -z "$left" ] || die "containers of $p left after down -v: $left"
  left="$(docker volume ls -q --filter "label=com.docker.compose.project=$p")"
  [ -z "$left" ] || die "volumes of $p left after down -v: $left"
  left="$(docker network ls -q --filter "label=com.docker.compose.project=$p")"
  [ -z "$left" ] || die "networks of $p left after down -v: $left"
  left="$(comm -13 <(echo "$shm_before") <(host_shm_snapshot "$p"))"
  [ -z "$left" ] || die "shared-memory files or tmpfs mounts left on the host after down -v of $p: $left"
  live_projects=("${live_projects[@]/$p}")
  pass "$p: down -v left no container, volume, network, /dev/shm or iceoryx2 file"
}

# poll_job NAME ADDR JOB T_JOB: one GetJob of a job submitted at T_JOB ($SECONDS), read into the
# caller's locals status stage unit uidx iter steps rate total running (bash scopes dynamically) and
# last_unit; logs the unit whenever it differs from the last poll's. Dies if the job failed, was cancelled or is not done after
# JOB_TIMEOUT; false once it succeeded, so a run's loop reads `while poll_job ...; do ...; done`.
poll_job() {
  local name="$1" addr="$2" job="$3" t_job="$4"
  read -r status stage unit uidx iter steps rate total running < <(job_state "$addr" "$job") \
    || die "[$name] GetJob $job failed"
  if [ "$unit" != "$last_unit" ]; then
    log "[$name] $status $stage $unit (unit $uidx) env_steps=$steps rate=${rate}/s"
    last_unit="$unit"
  fi
  case "$status" in
    succeeded) return 1 ;;
    failed|cancelled)
      die "[$name] job $job ended $status: $(rpc "$addr" GetJob "{\"job_id\":\"$job\"}" | json_get error)" ;;
  esac
  [ $((SECONDS - t_job)) -lt "$JOB_TIMEOUT" ] \
    || die "[$name] job $job not finished after ${JOB_TIMEOUT}s (last: $status $unit iteration $iter)"
}

# run_job NAME TRANSPORT ACTORS FAULTS(0|1): one project, one job; sets DIGEST and JOB_S.
run_job() {
  local name="$1" transport="$2" actors="$3" faults="$4"
  local p="metahrl-test-$run_id-$name" t_run=$SECONDS
  live_projects+=("$p")
  export METAHRL_ACTOR_TRANSPORT="$transport"
  log "[$name] compose up: $actors actor(s), transport $transport, project $p"
  local out
  out="$(compose "$p" up -d --scale "actor=$actors" 2>&1)" || die "compose up failed for $p: $out"
  wait_project_healthy "$p" 120
  pass "[$name] all $((actors + 2)) containers healthy"

  local addr; addr="$(api_addr "$p")"
  wait_api "$addr" 60
  local methods; methods="$("$GRPCURL" -plaintext "$addr" list metahrl.v1.Coordinator)"
  for m in SubmitJob GetJob ListJobs WatchJob CancelJob GetResults FetchJobFiles; do
    grep -qx "metahrl.v1.Coordinator.$m" <<<"$methods" || die "[$name] grpcurl list lacks $m: $methods"
  done
  pass "[$name] grpcurl list: metahrl.v1.Coordinator with its seven methods"

  # The calm run goes through the terminal client as docs/deploy.md does (submit,
  # watch, results, fetch); the fault runs through grpcurl, since they read the unit and the
  # iteration at every poll to place their faults.
  local job
  if [ "$faults" = 0 ]; then
    job="$(client "$addr" submit "$JOB_FILE")" || die "[$name] metahrl job submit failed: $job"
    [[ "$job" =~ ^job-[0-9]{6}$ ]] || die "[$name] metahrl job submit printed '$job', not a job id alone"
    pass "[$name] metahrl job submit printed the id alone ($job)"
  else
    job="$(submit_job "$addr" "$JOB_FILE")"
  fi
  local t_job=$SECONDS phase=0 killed="" last_unit="" scaled_steps=0
  local restart_unit="" restart_ckpt=0 min_after=-1 seen_after=0 restart_since=""
  local status stage unit uidx iter steps rate total running learner t_stop code it_now
  if [ "$faults" = 0 ]; then
    # watch's exit status is the job's outcome (0 succeeded, 1 failed, 3 cancelled, 2 usage or
    # connection); off a terminal it prints one line per change, the final state last.
    local watch_out rc=0
    watch_out="$(CLIENT_TIMEOUT="$JOB_TIMEOUT" client "$addr" watch "$job" 2>&1)" || rc=$?
    [ "$rc" = 0 ] || die "[$name] metahrl job watch exited $rc (1 failed, 3 cancelled, 2 usage or connection, 124 timeout): $(tail -n 3 <<<"$watch_out")"
    [ "$(wc -l <<<"$watch_out")" -ge 3 ] || die "[$name] metahrl job watch printed fewer than 3 progress lines: $watch_out"
    grep -q '^succeeded ' <<<"$(tail -n 1 <<<"$watch_out")" \
      || die "[$name] metahrl job watch's last line does not say succeeded: $(tail -n 1 <<<"$watch_out")"
    pass "[$name] metahrl job watch exited 0 after $(wc -l <<<"$watch_out") lines, the last: $(tail -n 1 <<<"$watch_out")"
    poll_job "$name" "$addr" "$job" "$t_job" && die "[$name] metahrl job watch ended while GetJob says $status"
  fi
  while [ "$faults" = 1 ] && poll_job "$name" "$addr" "$job" "$t_job"; do
    if [ "$status" = running ]; then
      case "$phase" in
        0) # Work is flowing: add three actors while it runs.
          if [ "$steps" -gt 0 ]; then
            out="$(compose "$p" up -d --no-recreate --scale actor=4 actor 2>&1)" \
              || die "[$name] scaling to 4 actors failed: $out"
            for c in $(compose "$p" ps -q actor); do wait_healthy "$c" 60; done
            [ "$(compose "$p" ps -q actor | wc -l)" -eq 4 ] || die "[$name] not 4 actor containers after --scale actor=4"
            pass "[$name] scaled to 4 actors mid-job (at $steps env steps)"
            scaled_steps="$steps"; phase=1
          fi ;;
        1) # The new actors took part (steps moved on): SIGKILL one of them, no goodbye.
          if [ "$steps" -gt "$scaled_steps" ]; then
            killed="$(docker inspect -f '{{.Name}}' "$(compose "$p" ps -q actor | tail -n 1)" | tr -d /)"
            docker kill "$killed" >/dev/null || die "[$name] docker kill $killed failed"
            pass "[$name] SIGKILLed actor $killed mid-job (at $steps env steps)"
            phase=2
          fi ;;
        2) # Restart the learner once a checkpoint of the current unit exists and the unit still
           # has iterations to go, so that resuming can be told from starting over: a skills unit
           # in its first half, so that enough is left for the unit to be still running when the
           # learner comes back (it may go on working for a few seconds after SIGTERM). Any
           # skills unit: waiting for a MAML one could see the job's last one pass between two
           # polls on a busy machine, and pre-training units checkpoint the same way.
          if [ "$stage" = skills ] && [ "$iter" -ge "$CHECKPOINT_EVERY" ] \
             && [ "$iter" -lt $((total / 2)) ]; then
            restart_unit="$unit"
            restart_ckpt=$(( iter / CHECKPOINT_EVERY * CHECKPOINT_EVERY ))
            learner="$(compose "$p" ps -q learner)"
            log "[$name] restarting the learner in $unit at iteration $iter of $total (checkpoint at $restart_ckpt)"
            # stop + start is what `docker restart` does, in two steps to see how the stop went.
            t_stop=$SECONDS
            restart_since="$(date -u +%Y-%m-%dT%H:%M:%S)"
            docker stop -t 30 "$learner" >/dev/null || die "[$name] docker stop of the learner failed"
            code="$(docker inspect -f '{{.State.ExitCode}}' "$learner")"
            if [ "$code" = 0 ]; then
              pass "[$name] the learner exited 0 on SIGTERM mid-unit ($((SECONDS - t_stop)) s)"
            else
              soft_fail "[$name] the learner did not exit on SIGTERM mid-unit: exit code $code after $((SECONDS - t_stop)) s (137 = SIGKILLed at the end of the 30 s grace period)"
            fi
            docker start "$learner" >/dev/null || die "[$name] docker start of the learner failed"
            phase=3
          fi ;;
        3) # Until the job ends: whenever the restarted unit is running, its iteration must not
           # be below the checkpoint. Read from the list of running units, not from the last
           # reporter: a pre-training unit beside it reports many times a second and would
           # hide it from nearly every poll. (Iteration 0 is a unit assigned but not yet
           # reporting.)
          it_now="$(running_iteration "$running" "$restart_unit")"
          if [ -n "$it_now" ] && [ "$it_now" -gt 0 ]; then
            seen_after=$((seen_after + 1))
            if [ "$min_after" -lt 0 ] || [ "$it_now" -lt "$min_after" ]; then min_after="$it_now"; fi
          fi ;;
      esac
    fi
    # Often enough to catch a unit's first half: a tiny job's units last a few seconds.
    sleep 0.3
  done
  JOB_S=$((SECONDS - t_job))
  pass "[$name] job $job succeeded in ${JOB_S}s"

  if [ "$faults" = 1 ]; then
    [ "$phase" -ge 3 ] || die "[$name] the job ended before every fault was injected (phase $phase of 3): make the job longer"
    [ "$seen_after" -gt 0 ] \
      || die "[$name] $restart_unit ended before the test saw it after the learner restart: cannot tell a resume from a restart; make the unit longer"
    [ "$min_after" -ge "$restart_ckpt" ] \
      || die "[$name] after the learner restart $restart_unit went back to iteration $min_after, below its checkpoint at $restart_ckpt: it started over instead of resuming"
    # The learner's own word: it logs each unit it starts with resumed=true|false. (Read whole,
    # then searched: `docker logs | grep -q` fails under pipefail when grep stops reading early.)
    local since_restart
    since_restart="$(docker logs --since "$restart_since" "$(compose "$p" ps -q learner)" 2>&1)"
    grep -q 'unit starts.*resumed=true' <<<"$since_restart" \
      || die "[$name] the restarted learner logged no \"unit starts ... resumed=true\": the unit was not resumed from a checkpoint"
    pass "[$name] learner restart: $restart_unit resumed from its checkpoint (iteration never below $restart_ckpt, lowest seen $min_after; learner logged resumed=true)"
  fi

  # Every actor registration used the transport asked for: a silent fallback would leave the
  # iceoryx2 path untested.
  local regs wrong
  regs="$(compose "$p" logs --no-color learner 2>&1 | grep 'actor registered' || true)"
  wrong="$(grep -v "transport=\"$transport\"" <<<"$regs" || true)"
  [ -n "$regs" ] || die "[$name] the learner logged no \"actor registered\" line"
  [ -z "$wrong" ] || die "[$name] actors registered with another transport than $transport: $wrong"
  pass "[$name] all $(wc -l <<<"$regs") actor registrations used $transport"

  DIGEST="$(results_digest "$addr" "$job" "$rows_t1" "$rows_f2" "$rows_t2")"
  log "[$name] result digest $DIGEST"
  local report
  report="$(docker exec "$(compose "$p" ps -q coordinator)" bash -c "ls /data/jobs/$job/report.md" 2>&1)" \
    || die "[$name] no report in the coordinator's volume at /data/jobs/$job/report.md: $report"
  pass "[$name] report at /data/jobs/$job/report.md in the coordinator's volume"

  if [ "$faults" = 0 ]; then
    local cdigest
    cdigest="$(client "$addr" results "$job" --json | json_get results_digest)" \
      || die "[$name] metahrl job results --json failed"
    [ "$cdigest" = "$DIGEST" ] || die "[$name] metahrl job results --json gives digest $cdigest, GetResults $DIGEST"
    pass "[$name] metahrl job results --json: the digest GetResults gives"
    # The job's files over the API equal the volume's, byte for byte. A finished job's
    # checkpoints/ is an empty folder, which fetch (files only) does not make.
    local tmp d
    tmp="$(mktemp -d)"
    client "$addr" fetch "$job" "$tmp/fetched" >/dev/null || { rm -rf "$tmp"; die "[$name] metahrl job fetch failed"; }
    docker cp "$(compose "$p" ps -q coordinator):/data/jobs/$job" "$tmp/volume" \
      || { rm -rf "$tmp"; die "[$name] docker cp of /data/jobs/$job failed"; }
    d="$(diff <(cd "$tmp/volume" && find . -type f | sort) <(cd "$tmp/fetched/$job" && find . -type f | sort))" \
      || { rm -rf "$tmp"; die "[$name] the fetched files are not the volume's: $d"; }
    d="$(diff -r "$tmp/volume" "$tmp/fetched/$job" 2>&1 | grep -v '^Only in .*: checkpoints$' || true)"
    local nfiles; nfiles="$(cd "$tmp/volume" && find . -type f | wc -l)"
    rm -rf "$tmp"
    [ -z "$d" ] || die "[$name] a fetched file's bytes differ from the volume's: $(head -n 5 <<<"$d")"
    pass "[$name] metahrl job fetch: DIR/$job equals the volume's /data/jobs/$job ($nfiles files)"
    # A second job cancelled at once: watch exits 3, list shows both.
    local second rc=0 listing
    second="$(client "$addr" submit "$JOB_FILE")" || die "[$name] second metahrl job submit failed"
    client "$addr" cancel "$second" >/dev/null || die "[$name] metahrl job cancel $second failed"
    CLIENT_TIMEOUT=120 client "$addr" watch "$second" >/dev/null 2>&1 || rc=$?
    [ "$rc" = 3 ] || die "[$name] metahrl job watch of a cancelled job exited $rc, not 3"
    listing="$(client "$addr" list)" || die "[$name] metahrl job list failed"
    grep -q "^$job	succeeded	" <<<"$listing" || die "[$name] metahrl job list lacks $job as succeeded: $listing"
    grep -q "^$second	cancel" <<<"$listing" || die "[$name] metahrl job list lacks $second as cancelled: $listing"
    rc=0; client "127.0.0.1:1" list >/dev/null 2>&1 || rc=$?
    [ "$rc" = 2 ] || die "metahrl job list against a closed port exited $rc, not 2"
    pass "[$name] metahrl job cancel and list: a cancelled job's watch exits 3, list shows both, no server exits 2"
  fi

  stop_and_clean "$p" "$killed"
  local what="$actors actor(s)"
  if [ "$faults" = 1 ]; then what="$actors -> 4 actors, 1 killed, learner restarted"; fi
  summary_runs+=("{\"run\":\"$name\",\"transport\":\"$transport\",\"actors\":\"$what\",\"job_s\":$JOB_S,\"run_s\":$((SECONDS - t_run)),\"digest\":\"$DIGEST\"}")
}

# learner_units CONTAINER: how many units the learner runs now, by its log ("unit starts" less
# "unit done" and "unit ended early"; read whole, then counted, as above).
learner_units() {
  local logs started ended
  logs="$(docker logs "$1" 2>&1)"
  started="$(grep -c 'unit starts' <<<"$logs" || true)"
  ended="$(grep -Ec 'unit done|unit ended early' <<<"$logs" || true)"
  echo $((started - ended))
}

container_ip() {
  docker inspect -f '{{range .NetworkSettings.Networks}}{{.IPAddress}} {{end}}' "$1" | awk '{print $1}'
}

# run_scaled: two learners, four actors (iceoryx2), one learner SIGKILLed while both run a unit;
# sets DIGEST and JOB_S.
run_scaled() {
  local name=scaled transport=iceoryx2
  local p="metahrl-test-$run_id-$name" t_run=$SECONDS
  live_projects+=("$p")
  export METAHRL_ACTOR_TRANSPORT="$transport"
  log "[$name] compose up: 2 learners, 4 actors, transport $transport, project $p"
  local out
  out="$(compose "$p" up -d --scale learner=2 --scale actor=4 2>&1)" || die "compose up failed for $p: $out"
  wait_project_healthy "$p" 120
  local learners
  read -r -a learners <<<"$(compose "$p" ps -q learner | sort | tr '\n' ' ')"
  [ "${#learners[@]}" -eq 2 ] || die "[$name] ${#learners[@]} learner containers after --scale learner=2"
  pass "[$name] all 7 containers healthy (2 learners, 4 actors)"

  local addr; addr="$(api_addr "$p")"
  wait_api "$addr" 60
  local job; job="$(submit_job "$addr" "$JOB_FILE")"
  local t_job=$SECONDS last_unit="" killed="" victim="" victim_ip="" victim_unit="" overlap=0 kill_since=""
  local status stage unit uidx iter steps rate total running busy0 busy1
  while poll_job "$name" "$addr" "$job" "$t_job"; do
    if [ -z "$killed" ] && [ "$status" = running ]; then
      busy0="$(learner_units "${learners[0]}")"
      busy1="$(learner_units "${learners[1]}")"
      if [ "$busy0" -gt 0 ] && [ "$busy1" -gt 0 ]; then
        overlap=1
        victim="${learners[1]}"
      elif [ "$uidx" -ge 4 ] && [ "$stage" = skills ] && [ "$iter" -ge "$CHECKPOINT_EVERY" ] \
           && [ "$iter" -lt $((total / 2)) ] && [ $((busy0 + busy1)) -gt 0 ]; then
        # Still one unit at a time by the third skill (no concurrent pipeline): kill the busy
        # learner in a unit past its first checkpoint, so the re-issue to the other learner and
        # the resume are still tested.
        if [ "$busy0" -gt 0 ]; then victim="${learners[0]}"; else victim="${learners[1]}"; fi
      fi
      if [ -n "$victim" ]; then
        victim_ip="$(container_ip "$victim")"
        victim_unit="$(docker logs "$victim" 2>&1 | grep 'unit starts' | tail -n 1 | sed -n 's/.* unit=\([^ ]*\).*/\1/p')"
        killed="$(docker inspect -f '{{.Name}}' "$victim" | tr -d /)"
        kill_since="$(date -u +%Y-%m-%dT%H:%M:%S)"
        docker kill "$victim" >/dev/null || die "[$name] docker kill $killed failed"
        pass "[$name] SIGKILLed learner $killed ($victim_ip) running $victim_unit (units running: $busy0 and $busy1)"
      fi
    fi
    sleep 0.3
  done
  JOB_S=$((SECONDS - t_job))
  pass "[$name] job $job succeeded in ${JOB_S}s"
  [ -n "$killed" ] || die "[$name] the job ended before a learner was killed: make the job longer"

  # The coordinator's word: the killed learner's unit went to the other one.
  local coord_logs failed again
  coord_logs="$(docker logs --since "$kill_since" "$(compose "$p" ps -q coordinator)" 2>&1)"
  failed="$(grep 'learner unavailable' <<<"$coord_logs" | grep "unit=$victim_unit " | grep "learner=$victim_ip:" || true)"
  [ -n "$failed" ] || die "[$name] the coordinator logged no failure of $victim_unit on $victim_ip after the kill"
  again="$(grep 'unit assigned to a learner' <<<"$coord_logs" | grep "unit=$victim_unit " | grep -v "learner=$victim_ip:" || true)"
  [ -n "$again" ] || die "[$name] the coordinator did not give $victim_unit to the other learner after the kill"
  if grep -q 'resumed=true' <<<"$again"; then
    log "[$name] $victim_unit resumed from its checkpoint on the other learner"
  else
    log "[$name] $victim_unit started over on the other learner (killed before its first checkpoint)"
  fi
  pass "[$name] $victim_unit went again to the other learner after the kill"

  # Every actor served every learner: each learner logged four registrations.
  local c regs n
  for c in "${learners[@]}"; do
    regs="$(docker logs "$c" 2>&1 | grep 'actor registered' || true)"
    n="$(grep -o 'name="[^"]*"' <<<"$regs" | sort -u | wc -l)"
    [ "$n" -ge 4 ] || die "[$name] learner $(container_ip "$c") saw $n of the 4 actors: $regs"
    if grep -qv "transport=\"$transport\"" <<<"$regs"; then
      die "[$name] actors registered with another transport than $transport: $regs"
    fi
  done
  pass "[$name] all 4 actors registered with both learners over $transport"

  DIGEST="$(results_digest "$addr" "$job" "$rows_t1" "$rows_f2" "$rows_t2")"
  log "[$name] result digest $DIGEST"
  stop_and_clean "$p" "$killed"
  summary_runs+=("{\"run\":\"$name\",\"transport\":\"$transport\",\"actors\":\"2 learners, 4 actors, 1 learner killed\",\"job_s\":$JOB_S,\"run_s\":$((SECONDS - t_run)),\"digest\":\"$DIGEST\"}")
  [ "$overlap" = 1 ] \
    || soft_fail "[$name] no two units ran at the same time on different learners (the coordinator ran one unit at a time: is the concurrent pipeline in?)"
}

# --- 2., 3. and 4. --------------------------------------------------------------------------
run_job calm grpc 2 0
calm_digest="$DIGEST"
run_job faults iceoryx2 1 1
faults_digest="$DIGEST"
run_scaled
scaled_digest="$DIGEST"

[ "$calm_digest" = "$faults_digest" ] \
  || die "result digests differ: calm $calm_digest, with faults $faults_digest"
pass "result digest with faults = undisturbed run ($calm_digest)"
[ "$calm_digest" = "$scaled_digest" ] \
  || die "result digests differ: calm $calm_digest, two learners with one killed $scaled_digest"
pass "result digest with two learners, one killed = undisturbed run ($calm_digest)"

# The recorded digest of tiny-job.json (TINY_DIGEST, in lib.sh, which says when it changes).
# Another job file (METAHRL_TEST_JOB) has no reference.
if [ "$JOB_FILE" = "$deploy_dir/tiny-job.json" ]; then
  if [ "$calm_digest" = "$TINY_DIGEST" ]; then
    pass "result digest = the recorded one of tiny-job.json"
  else
    soft_fail "result digest $calm_digest differs from the recorded $TINY_DIGEST of tiny-job.json"
  fi
fi

wall=$((SECONDS - started))
echo "{\"test\":\"deploy\",\"wall_s\":$wall,\"job\":\"$(basename "$JOB_FILE")\",\"runs\":[$(IFS=,; echo "${summary_runs[*]}")]}"
echo "deploy-test: wall time ${wall}s; digests: calm $calm_digest, faults $faults_digest, scaled $scaled_digest"
if [ "${#soft_failures[@]}" -gt 0 ]; then
  printf '[%s] FAIL: %s\n' "$script_name" "${soft_failures[@]}" >&2
  trap - EXIT
  echo "deploy-test: $passed passed, ${#soft_failures[@]} failed"
  exit 1
fi
echo "deploy-test: $passed passed, 0 failed"
