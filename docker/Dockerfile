# FibVLA-serve, CPU image. Build from the repository root:
#   docker build -f docker/Dockerfile -t fibvla-serve .
#   docker run --rm -p 50051:50051 -p 8000:8000 -p 7447:7447 -p 8080:8080 fibvla-serve
# The embedded default model is inside the binary: no volume needed. Mount
# a LeRobot checkpoint and pass `--checkpoint /models/NAME` to serve another.
FROM rust:1.95-bookworm AS build
WORKDIR /src
COPY . .
RUN cargo build --release --locked -p fibvla --bin fibvla \
 && cargo build --release --locked -p fibvla-client --bin fibvla-sim --bin fibvla-client

FROM debian:bookworm-slim
RUN apt-get update \
 && apt-get install -y --no-install-recommends ca-certificates curl \
 && rm -rf /var/lib/apt/lists/* \
 && useradd --system --create-home --uid 10001 fibvla
COPY --from=build /src/target/release/fibvla /src/target/release/fibvla-sim /src/target/release/fibvla-client /usr/local/bin/
USER fibvla
ENV XDG_CACHE_HOME=/home/fibvla/.cache
EXPOSE 50051 8000 7447 8080
HEALTHCHECK --interval=10s --timeout=3s --start-period=60s \
  CMD curl -fsS http://127.0.0.1:8080/readyz || exit 1
# Listen on every interface inside the container.
ENTRYPOINT ["fibvla", "serve", \
  "--grpc-addr", "0.0.0.0:50051", "--http-addr", "0.0.0.0:8080", \
  "--openpi-addr", "0.0.0.0:8000", "--zenoh-listen", "tcp/0.0.0.0:7447"]
