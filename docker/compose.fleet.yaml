# docker compose -f docker/compose.fleet.yaml up --build
# A fleet of three `fibvla serve` replicas behind HAProxy (docker/haproxy.cfg:
# gRPC on localhost:50050, sessions kept on their replica by the
# x-fibvla-session header), a zenohd router the replicas join as Zenoh
# clients, and a simulator client playing 50 episodes through the balancer.
# Each replica's dashboard and /metrics: http://localhost:8081..8083.
# Zenoh: the replicas form a Zenoh fleet behind zenohd (localhost:7447):
# each Zenoh session is placed on one replica, whose keys only it receives
# (docs/fleet.md).
name: fibvla-fleet

# One definition for the three replicas. The image's HEALTHCHECK (/readyz:
# unhealthy while loading and while draining) is theirs, as in compose.yaml.
x-replica: &replica
  build:
    context: ..
    dockerfile: docker/Dockerfile
  # One tag for all: the second and third builds are cache hits.
  image: fibvla-serve:fleet
  environment: &replica-env
    FIBVLA_DRAIN_TIMEOUT_S: "30"
    # On SIGTERM a replica hands its gRPC sessions through the balancer to
    # the others (docs/fleet.md, Handoff).
    FIBVLA_HANDOFF_TO: http://haproxy:50050
    FIBVLA_ZENOH_MODE: client
    FIBVLA_ZENOH_CONNECT: tcp/zenohd:7447
    FIBVLA_ZENOH_FLEET: "true"
    # ... and its Zenoh sessions to the other live replicas.
    FIBVLA_ZENOH_HANDOFF: "true"
    # A Zenoh client does not listen; the router does.
    FIBVLA_ZENOH_LISTEN: ""
  # Above FIBVLA_DRAIN_TIMEOUT_S: `docker compose stop` (SIGTERM) lets a
  # replica finish its open sessions before SIGKILL (the default is 10 s).
  stop_grace_period: 45s
  depends_on:
    - zenohd

services:
  zenohd:
    # The router of the same Zenoh release as the server's zenoh crate.
    image: eclipse/zenoh:1.10.2
    command: ["--listen", "tcp/0.0.0.0:7447", "--no-multicast-scouting"]
    ports:
      - "7447:7447"
  replica1:
    <<: *replica
    environment:
      <<: *replica-env
      FIBVLA_REPLICA: replica1
    ports:
      - "8081:8080"
  replica2:
    <<: *replica
    environment:
      <<: *replica-env
      FIBVLA_REPLICA: replica2
    ports:
      - "8082:8080"
  replica3:
    <<: *replica
    environment:
      <<: *replica-env
      FIBVLA_REPLICA: replica3
    ports:
      - "8083:8080"
  haproxy:
    image: haproxy:2.6
    volumes:
      # Servers r1..r3 at replica1..3:50051, health checks on :8080/readyz.
      - ./haproxy.cfg:/usr/local/etc/haproxy/haproxy.cfg:ro
    ports:
      - "50050:50050"
    # Started, not healthy: HAProxy's own checks put replicas in rotation
    # as they become ready.
    depends_on:
      - replica1
      - replica2
      - replica3
  sim:
    image: fibvla-serve:fleet
    build:
      context: ..
      dockerfile: docker/Dockerfile
    entrypoint: ["fibvla-sim", "run", "--server", "http://haproxy:50050", "--episodes", "50"]
    depends_on:
      haproxy:
        condition: service_started
      replica1:
        condition: service_healthy
      replica2:
        condition: service_healthy
      replica3:
        condition: service_healthy
