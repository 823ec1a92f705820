# docker compose -f docker/compose.yaml up --build
# The server on the embedded default, and a simulator client playing the
# shell game against it over gRPC.
services:
  server:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    ports:
      - "50051:50051"
      - "8000:8000"
      - "7447:7447"
      - "8080:8080"
  sim:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    entrypoint: ["fibvla-sim", "run", "--server", "http://server:50051", "--episodes", "50"]
    depends_on:
      server:
        condition: service_healthy
