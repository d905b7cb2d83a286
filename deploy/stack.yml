# Swarm overrides of docker-compose.yml: the same services as a stack, actors as a replicated
# service spread over the nodes.
#
#   METAHRL_ENV_FILE=metahrl.env docker stack deploy -c deploy/docker-compose.yml -c deploy/stack.yml metahrl
#   docker service scale metahrl_actor=8
#
# What a stack does differently (docker stack deploy warns about the keys it ignores):
# - No `.env` file is read: METAHRL_ENV_FILE (and any other setting) comes from the shell.
# - `restart` is ignored: restart policies are below, under `deploy`.
# - Ports are published in host mode, on the node that runs the task, on all its interfaces
#   (a stack cannot bind one address, so the compose file's 127.0.0.1 does not apply): clients
#   address that node. The coordinator and the learner are single replicas, so the ingress
#   routing mesh would add nothing; on machines like the project's CI it does not forward at all.
#   Firewall the ports, or keep the nodes on a private network.
# - Named volumes are per node. The coordinator's (job database, artifacts) stays on one node
#   because the coordinator is pinned to a manager, and so does its bind-mounted config file
#   (deploy/config/coordinator.json on the node you deploy from). The shm and iceoryx2 tmpfs
#   volumes are per node too, so only actors on the learner's node could share its memory:
#   actors here use gRPC, which works from any node.
services:
  coordinator:
    # Same published ports as the compose file (the entries are merged by published port), in
    # host mode.
    ports:
      - {target: 50051, published: "${METAHRL_API_PORT-50051}", mode: host}
      - {target: 9101, published: "${METAHRL_COORDINATOR_METRICS_PORT-9101}", mode: host}
    deploy:
      replicas: 1
      placement:
        constraints: [node.role == manager]
      restart_policy:
        condition: any
        delay: 2s
  learner:
    ports:
      - {target: 50052, published: "${METAHRL_LEARNER_PORT-50052}", mode: host}
      - {target: 50061, published: "${METAHRL_ACTOR_PORT-50061}", mode: host}
      - {target: 9102, published: "${METAHRL_LEARNER_METRICS_PORT-9102}", mode: host}
      # The compose file publishes the learner on free host ports unless told otherwise (no
      # published port, for `--scale learner=N`), which a stack merges into one ingress entry,
      # and dnsrr refuses ingress: this host-mode entry with the same key (published 0) takes
      # its place, one more /metrics port chosen by Docker. With METAHRL_LEARNER_METRICS_PORT
      # set it merges with the entry above; `protocol` is spelled out only so that the two
      # items differ, as the schema wants.
      - {target: 9102, published: "${METAHRL_LEARNER_METRICS_PORT:-0}", mode: host, protocol: tcp}
    deploy:
      replicas: 1
      # Service names resolve to the task's own address instead of a virtual IP: a single
      # replica gains nothing from the IPVS load balancer, and where it does not work (as on this
      # project's machines) actors and the coordinator could not reach the learner at all.
      endpoint_mode: dnsrr
      placement:
        # The learner holds no job state, so it may run anywhere; a label lets it have the
        # node with the most cores (docker node update --label-add metahrl.learner=true NODE).
        preferences:
          - spread: node.labels.metahrl.learner
      restart_policy:
        condition: any
        delay: 2s
  actor:
    command:
      - --learner
      - ${METAHRL_ACTOR_LEARNER:-http://learner:50061}
      - --transport
      - grpc
      - --threads
      - "${METAHRL_ACTOR_WORKERS:-1}"
    deploy:
      replicas: ${METAHRL_ACTORS:-2}
      restart_policy:
        # any, not on-failure: an actor that the health check stopped exits 0 on SIGTERM, and
        # the service must still get its replica back.
        condition: any
        delay: 2s
