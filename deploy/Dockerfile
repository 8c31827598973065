# syntax=docker/dockerfile:1
# The one flyscan binary in a small non-root image. Build from the repository's root:
#   docker build -f deploy/Dockerfile -t flyscan .
# The same image runs `flyscan serve` (the default command) and `flyscan worker`.

FROM rust:1.95-bookworm AS build
# aws-lc-sys (rustls' crypto) may want cmake; the bundled SQLite wants a C compiler (present).
RUN apt-get update \
 && apt-get install -y --no-install-recommends cmake \
 && rm -rf /var/lib/apt/lists/*
WORKDIR /src
COPY . .
RUN --mount=type=cache,target=/usr/local/cargo/registry \
    --mount=type=cache,target=/src/target \
    cargo build --release --locked -p flyscan \
 && install -D -m 0755 target/release/flyscan /out/flyscan

FROM debian:bookworm-slim
# CA roots for S3 over HTTPS and managed PostgreSQL; a TrueType font for the report pictures.
RUN apt-get update \
 && apt-get install -y --no-install-recommends ca-certificates fonts-dejavu-core \
 && rm -rf /var/lib/apt/lists/* \
 && useradd --system --uid 10001 --user-group --home-dir /var/lib/flyscan --create-home flyscan
COPY --from=build /out/flyscan /usr/local/bin/flyscan
USER 10001:10001
WORKDIR /var/lib/flyscan
ENV FLYSCAN_LISTEN=0.0.0.0:8080 \
    FLYSCAN_DATA=/var/lib/flyscan \
    FLYSCAN_FONT=/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf
EXPOSE 8080
ENTRYPOINT ["flyscan"]
CMD ["serve", "--workers", "0"]
