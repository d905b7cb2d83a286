# `docker-compose up` / `docker compose up` from the repository root: the services of
# deploy/docker-compose.yml (the file to read and edit; see docs/deploy.md), and the
# optional `tensorboard` of deploy/tensorboard.yml (profile `tensorboard`: `up` alone leaves it
# out). The project is `metahrl` whichever file compose is given: COMPOSE_PROJECT_NAME in the
# `.env` beside each (deploy/build-images.sh writes both), so `docker-compose -f
# deploy/docker-compose.yml ps` sees what `docker-compose up` here started.
#
# Written with `extends` rather than `include:` because `include:` needs Compose v2.20+, and the
# Compose on Debian bookworm (1.29) does not know it; a symlink would not do, since compose
# resolves the relative paths (env file, config mount) against the directory of the file it was
# given. `extends` keeps those paths relative to deploy/ but does not copy top-level volumes, so
# they are repeated below: keep them in step with deploy/docker-compose.yml (deploy/test.sh
# checks that this file gives the configuration of deploy/docker-compose.yml with
# deploy/tensorboard.yml).
services:
  coordinator:
    extends: {file: deploy/docker-compose.yml, service: coordinator}
  learner:
    extends: {file: deploy/docker-compose.yml, service: learner}
  actor:
    extends: {file: deploy/docker-compose.yml, service: actor}
  tensorboard:
    extends: {file: deploy/tensorboard.yml, service: tensorboard}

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
