# FibVLA-serve, CPU image. Build from the repository root:
#   docker build -f docker/Dockerfile -t fibvla-serve .
#   docker run --rm -p 50051:50051 -p 8000:8000 -p 7447:7447 -p 8080:8080 fibvla-serve
# The embedded default model is inside the binary: no volume needed. Mount
# a LeRobot checkpoint and pass `--checkpoint /models/NAME` to serve another.
# Every `fibvla serve` flag also reads a FIBVLA_* variable (see
# `fibvla serve --help`); the ENV lines below are the container defaults.
FROM rust:1.95-bookworm AS chef
RUN cargo install --locked cargo-chef@0.1.77
WORKDIR /src

# The dependency recipe: changes only when a manifest or Cargo.lock does.
FROM chef AS plan
COPY . .
RUN cargo chef prepare --recipe-path recipe.json

FROM chef AS build
# Dependencies in their own layer (candle, tonic, zenoh: most of the build
# time), reused until the recipe changes; a source edit rebuilds from the
# COPY below.
COPY --from=plan /src/recipe.json recipe.json
RUN cargo chef cook --release --locked --recipe-path recipe.json -p fibvla -p fibvla-sim -p fibvla-client --features fibvla-client/synthetic
COPY . .
RUN cargo build --release --locked -p fibvla --bin fibvla \
 && cargo build --release --locked -p fibvla-sim --bin fibvla-sim -p fibvla-client --bin fibvla-client --features fibvla-client/synthetic \
 && mkdir -p /out \
 && cp target/release/fibvla target/release/fibvla-sim target/release/fibvla-client /out/

FROM debian:bookworm-slim
RUN apt-get update \
 && apt-get install -y --no-install-recommends ca-certificates curl \
 && rm -rf /var/lib/apt/lists/* \
 && useradd --system --create-home --uid 10001 fibvla
COPY --from=build /out/ /usr/local/bin/
USER fibvla
ENV XDG_CACHE_HOME=/home/fibvla/.cache \
    FIBVLA_GRPC_ADDR=0.0.0.0:50051 \
    FIBVLA_HTTP_ADDR=0.0.0.0:8080 \
    FIBVLA_OPENPI_ADDR=0.0.0.0:8000 \
    FIBVLA_ZENOH_LISTEN=tcp/0.0.0.0:7447
EXPOSE 50051 8000 7447 8080
HEALTHCHECK --interval=10s --timeout=3s --start-period=60s \
  CMD curl -fsS http://127.0.0.1:8080/readyz || exit 1
ENTRYPOINT ["fibvla", "serve"]
