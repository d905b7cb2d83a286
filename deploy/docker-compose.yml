# metahrl as three services: the coordinator (job API, job database, artifacts), the learner (PPO
# and MAML updates, the rollout pool) and actors (MuJoCo rollouts), scalable with
# `--scale actor=N` and `--scale learner=M`: the coordinator and every actor resolve `learner`
# to all its replicas (Docker's DNS answers with each one's address), the coordinator hands
# each unit to the least busy learner and every actor serves every learner. The image is metahrl:local from deploy/build-images.sh (no registry needed),
# or whatever METAHRL_IMAGE names (e.g. one built from deploy/Dockerfile).
#
#   bash deploy/build-images.sh && docker-compose -f deploy/docker-compose.yml up -d
#
# On a fresh clone compose stops at once with "Couldn't find env file: .../deploy/metahrl.env,
# written by 'bash deploy/build-images.sh' (run it first; ...)": that is the one command to run
# first. It writes the tokens file deploy/metahrl.env (random tokens), the `.env` files (here
# and at the repository root) that name it as METAHRL_ENV_FILE and set COMPOSE_PROJECT_NAME=metahrl
# (so this file and the root docker-compose.yml are one project, not `deploy` and the clone's
# folder name), and builds metahrl:local from local parts (`bash deploy/build-images.sh env`
# writes only the files). That message is the
# default of METAHRL_ENV_FILE, so the missing file's name says what makes it. It is not a
# required variable (`${METAHRL_ENV_FILE:?message}`): docker stack deploy's loader (Docker 20.10
# to at least 28) reads a message with a `-` in it as `${NAME-default}` and opens a file named
# after the rest of the message, while `:-` is read alike by Compose 1.29, Compose v2 and the
# stack loader. An optional env file would need Compose v2.24 (`required: false`), which Compose
# 1.29 refuses. `docker stack deploy` reads no `.env`: see stack.yml.
# With a registry, `docker compose up --build` builds the image from deploy/Dockerfile (the
# `build:` key below); compose also builds it on `up` when the image does not exist yet.
#
# Settings, all optional, read by compose from the shell or a .env file beside this one:
#   METAHRL_IMAGE            image of every service                     [metahrl:local]
#   METAHRL_PUBLISH_ADDR     host address the ports are published on    [127.0.0.1]
#                            (0.0.0.0 for remote actors, see docs/deploy.md)
#   METAHRL_API_PORT, METAHRL_COORDINATOR_METRICS_PORT
#                            the coordinator's host ports [50051, 9101]; set to an empty
#                            string for a free port chosen by Docker (the tests do)
#   METAHRL_LEARNER_PORT, METAHRL_ACTOR_PORT, METAHRL_LEARNER_METRICS_PORT
#                            the learner's host ports (coordinator link 50052, actors' pool
#                            50061, /metrics 9102) [free ports chosen by Docker]: fixed ones
#                            would collide with `--scale learner=2`. `docker-compose port
#                            [--index=N] learner 50061` tells which; a remote actor (docs/deploy.md)
#                            takes them all, comma-separated, or run one learner
#                            with METAHRL_ACTOR_PORT=50061 for a fixed address
#   METAHRL_ACTOR_TRANSPORT  iceoryx2 (shared memory with the learner, same host) or grpc
#                            [iceoryx2]
#   METAHRL_ACTOR_WORKERS    rollout threads per actor container        [1]
#   METAHRL_SHM_SIZE         size of the shared-memory tmpfs            [1g]
# The tokens come from deploy/metahrl.env (see metahrl.env.example; METAHRL_ENV_FILE names it,
# set by the .env files build-images.sh writes, its default a message); the coordinator's own
# settings from config/coordinator.json, mounted read-only.
#
# This file is written for Compose 1.27+ and Compose v2 (the Compose Specification, no `version`
# key), and `docker stack deploy` reads it too: see stack.yml. There is no `depends_on`: a stack
# ignores it, so the services must not rely on start order anyway (actors and the coordinator
# retry until the learner answers), and compose's `extends` (the root docker-compose.yml) refuses
# services that have it.

x-service: &service
  image: ${METAHRL_IMAGE:-metahrl:local}
  # How the image appears when it does not exist: built from source with deploy/Dockerfile
  # (needs a registry for its base images; hosts without one run deploy/build-images.sh, whose
  # metahrl:local compose then uses as it is). `docker stack deploy` ignores this key.
  build:
    context: ..
    dockerfile: deploy/Dockerfile
  # docker-init as PID 1 forwards SIGTERM to metahrl and reaps; metahrl itself finishes its
  # current work on SIGTERM and exits 0, so `docker-compose stop`/`down` are clean.
  init: true
  stop_signal: SIGTERM
  # metahrl.env, named by the .env files build-images.sh writes (relative to this directory);
  # the default is the fresh-clone message (see the top of this file): no `}` in it.
  env_file: "${METAHRL_ENV_FILE:-metahrl.env, written by 'bash deploy/build-images.sh' (run it first; docker stack deploy also needs METAHRL_ENV_FILE=metahrl.env in the shell)}"
  environment:
    # Plain log lines for `docker logs` and log shippers (tracing-subscriber honours NO_COLOR).
    NO_COLOR: "1"
  restart: unless-stopped

services:
  coordinator:
    <<: *service
    command:
      - coordinator
      - --config
      - /etc/metahrl/coordinator.json
      - --learner
      - http://learner:50052
    volumes:
      # The job database (coordinator.redb) and every job's artifacts (jobs/<job id>/).
      - data:/data
      - ./config/coordinator.json:/etc/metahrl/coordinator.json:ro
    ports:
      - "${METAHRL_PUBLISH_ADDR:-127.0.0.1}:${METAHRL_API_PORT-50051}:50051"
      - "${METAHRL_PUBLISH_ADDR:-127.0.0.1}:${METAHRL_COORDINATOR_METRICS_PORT-9101}:9101"
    healthcheck:
      # grpc.health.v1 (no token needed): SERVING while the job API accepts work.
      test: ["CMD", "/usr/local/bin/metahrl", "health", "--addr", "http://127.0.0.1:50051", "--service", "metahrl.v1.Coordinator"]
      interval: 5s
      timeout: 3s
      retries: 6
      start_period: 10s
    # Long enough for the running unit to write its checkpoint and the database to close.
    stop_grace_period: 30s

  learner:
    <<: *service
    command:
      - learner
      - --listen
      - 0.0.0.0:50052
      - --actor-listen
      - 0.0.0.0:50061
      - --metrics-listen
      - 0.0.0.0:9102
      - --data-dir
      - /data/learner
    volumes:
      # Scratch only: the learner holds no job state (the coordinator sends each unit with its
      # checkpoint), so losing this volume loses nothing.
      - learner-data:/data
      # Shared memory and iceoryx2's node/service files, shared with the actors of this host. A
      # named tmpfs volume rather than `ipc: service:learner`: a restarted learner container gets
      # a fresh /dev/shm of its own while actors that joined its IPC namespace keep the old one,
      # so the two would no longer see each other's segments. A volume outlives the restart.
      - shm:/dev/shm
      - iceoryx2:/tmp/iceoryx2
    # Free host ports by default, so that replicas (`--scale learner=2`) do not collide; inside
    # the project every service reaches each replica on the container ports.
    ports:
      - "${METAHRL_PUBLISH_ADDR:-127.0.0.1}:${METAHRL_LEARNER_PORT-}:50052"
      - "${METAHRL_PUBLISH_ADDR:-127.0.0.1}:${METAHRL_ACTOR_PORT-}:50061"
      - "${METAHRL_PUBLISH_ADDR:-127.0.0.1}:${METAHRL_LEARNER_METRICS_PORT-}:9102"
    healthcheck:
      # Both listeners: the coordinator link by grpc.health.v1, the actors' pool by a TCP connect.
      test:
        - CMD
        - bash
        - -c
        - /usr/local/bin/metahrl health --addr http://127.0.0.1:50052 --service metahrl.v1.Learner && exec 3<>/dev/tcp/127.0.0.1/50061
      interval: 5s
      timeout: 3s
      retries: 6
      start_period: 10s
    stop_grace_period: 30s

  actor:
    <<: *service
    # The container's hostname as the actor's name, so that the pool's logs tell the replicas
    # apart (the default, actor-<pid>, is the same small pid in every container).
    entrypoint: ["bash", "-c", "exec metahrl actor --name \"$$HOSTNAME\" \"$$@\"", "metahrl-actor"]
    command:
      - --learner
      - ${METAHRL_ACTOR_LEARNER:-http://learner:50061}
      - --transport
      - ${METAHRL_ACTOR_TRANSPORT:-iceoryx2}
      - --threads
      - "${METAHRL_ACTOR_WORKERS:-1}"
    volumes:
      - shm:/dev/shm
      - iceoryx2:/tmp/iceoryx2
    healthcheck:
      # An actor has no listener of its own; what can go wrong from its side is reaching the pool.
      test:
        - CMD
        - bash
        - -c
        - u='${METAHRL_ACTOR_LEARNER:-http://learner:50061}'; u=$${u#*://}; exec 3<>/dev/tcp/$${u%:*}/$${u##*:}
      interval: 10s
      timeout: 3s
      retries: 3
      start_period: 10s
    # A SIGTERM'd actor returns its current tasks; SIGKILL after this is what `docker kill` does
    # anyway, and the pool re-issues a lost actor's tasks.
    stop_grace_period: 15s
    deploy:
      # Swarm: actors are the replicated service (`docker service scale <stack>_actor=N`).
      replicas: 1

volumes:
  data: {}
  learner-data: {}
  shm:
    driver: local
    driver_opts:
      type: tmpfs
      device: tmpfs
      o: "size=${METAHRL_SHM_SIZE:-1g},mode=1777"
  iceoryx2:
    driver: local
    driver_opts:
      type: tmpfs
      device: tmpfs
      o: "size=64m,mode=1777"
