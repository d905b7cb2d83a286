# TensorBoard on the jobs of the compose deployment, optional: the service is in the profile
# `tensorboard`, so a plain `up` leaves it out. Its image is not built by default either:
#
#   bash deploy/build-images.sh tensorboard                        # metahrl/tensorboard:local
#   docker-compose --profile tensorboard up -d tensorboard         # from the repository root
#   docker-compose -f deploy/docker-compose.yml -f deploy/tensorboard.yml --profile tensorboard up -d tensorboard
#
# then http://127.0.0.1:6006 (METAHRL_TENSORBOARD_PORT). `make docker-up TENSORBOARD=1` does
# all of it.
#
# A file of its own rather than a service in deploy/docker-compose.yml: `docker stack deploy`
# reads that file too, and its loader refuses `profiles` (Docker 20.10: "Additional property
# profiles is not allowed"); a stack would also run the service on every deploy. The root
# docker-compose.yml extends this service, so from the root it is one more service of the
# project. Compose 1.28+ and v2 know profiles.
services:
  tensorboard:
    image: ${METAHRL_TENSORBOARD_IMAGE:-metahrl/tensorboard:local}
    profiles: [tensorboard]
    # The coordinator's volume, read-only: every job directory's tensorboard/<unit>/ event
    # files, rewritten by the coordinator as each stage of a job finishes (TensorBoard rereads
    # them every 30 s, its --reload_interval). Read-only, so nothing here can touch the jobs.
    volumes:
      - data:/data:ro
    ports:
      - "${METAHRL_PUBLISH_ADDR:-127.0.0.1}:${METAHRL_TENSORBOARD_PORT-6006}:6006"
    init: true
    restart: unless-stopped
