# docker compose -f docker/compose.yaml up --build
# A zenohd router, the server on the embedded default joining it as a Zenoh
# client (gRPC, openpi and HTTP on their usual ports), and a simulator
# client playing the shell game against the server over gRPC. Zenoh peers
# (client/python/zenoh_sim.py, libero_eval.py --mode zenoh) connect to the
# router: tcp/localhost:7447 from the host.
services:
  zenohd:
    # The router of the same Zenoh release as the server's zenoh crate.
    image: eclipse/zenoh:1.10.2
    command: ["--listen", "tcp/0.0.0.0:7447", "--no-multicast-scouting"]
    ports:
      - "7447:7447"
  server:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    environment:
      FIBVLA_ZENOH_MODE: client
      FIBVLA_ZENOH_CONNECT: tcp/zenohd:7447
      # A Zenoh client does not listen; the router does.
      FIBVLA_ZENOH_LISTEN: ""
    ports:
      - "50051:50051"
      - "8000:8000"
      - "8080:8080"
    depends_on:
      - zenohd
  sim:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    entrypoint: ["fibvla-sim", "run", "--server", "http://server:50051", "--episodes", "50"]
    depends_on:
      server:
        condition: service_healthy
