# hairbake in a container: one image for the API nodes (`hairbake serve`) and the workers
# (`hairbake worker`). Build from the repository root:
#   docker build -f deploy/Dockerfile -t hairbake .
# Stage 1 builds the release binary with the toolchain the crate declares; stage 2 is a slim
# Debian with the binary alone, run as an unprivileged user.
FROM rust:1.95-bookworm AS build
WORKDIR /src
COPY Cargo.toml Cargo.lock build.rs ./
COPY src src
COPY proto proto
COPY assets assets
COPY benches benches
# The library's tests and benchmarks are not needed to build the binary.
RUN cargo build --release --locked --bin hairbake && strip target/release/hairbake

FROM debian:bookworm-slim
# The CA certificates verify an S3 store's TLS (rustls reads the system's roots).
RUN apt-get update && apt-get install -y --no-install-recommends ca-certificates && rm -rf /var/lib/apt/lists/*
RUN useradd --system --uid 10001 --home-dir /var/lib/hairbake --create-home hairbake \
    && mkdir /store && chown hairbake:hairbake /store
# /store is the shared store's mount point: a new named volume there takes its owner.
COPY --from=build /src/target/release/hairbake /usr/local/bin/hairbake
USER hairbake
WORKDIR /var/lib/hairbake
# Every flag of serve and worker also reads a HAIRBAKE_* variable (see the README's table).
ENV HAIRBAKE_DATA=/var/lib/hairbake/data \
    HAIRBAKE_ADDR=0.0.0.0:8080
EXPOSE 8080
STOPSIGNAL SIGTERM
ENTRYPOINT ["/usr/local/bin/hairbake"]
CMD ["serve"]
