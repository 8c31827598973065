# flyscan scale-out on one host: PostgreSQL, MinIO (S3), the API server and two workers.
#   docker compose -f deploy/compose.yaml up -d --build
#   docker compose -f deploy/compose.yaml run --rm server token create --project demo --role admin
# The one-shot `migrate` service applies the database migrations once; the server and the
# workers start after it succeeded (they refuse a database whose schema is behind), and the
# workers wait for the server.
# Change the passwords and FLYSCAN_OPERATOR_TOKEN below before exposing anything (see README.md).

x-flyscan: &flyscan
  image: flyscan:latest
  restart: unless-stopped
  environment: &flyscan-env
    DATABASE_URL: postgres://flyscan:flyscan-change-me@postgres:5432/flyscan
    FLYSCAN_STORE_URL: s3://flyscan/objects
    AWS_ENDPOINT: http://minio:9000
    AWS_REGION: us-east-1
    AWS_ACCESS_KEY_ID: flyscan
    AWS_SECRET_ACCESS_KEY: flyscan-minio-change-me
    RUST_LOG: info

services:
  postgres:
    image: postgres:17
    restart: unless-stopped
    environment:
      POSTGRES_USER: flyscan
      POSTGRES_PASSWORD: flyscan-change-me
      POSTGRES_DB: flyscan
    volumes:
      - postgres:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD", "pg_isready", "-U", "flyscan", "-d", "flyscan"]
      interval: 5s
      timeout: 5s
      retries: 20

  minio:
    image: minio/minio:latest
    restart: unless-stopped
    command: ["server", "/data", "--console-address", ":9001"]
    environment:
      MINIO_ROOT_USER: flyscan
      MINIO_ROOT_PASSWORD: flyscan-minio-change-me
    volumes:
      - objects:/data
    healthcheck:
      test: ["CMD", "mc", "ready", "local"]
      interval: 5s
      timeout: 5s
      retries: 20

  # Creates the bucket once (MinIO itself removes multipart uploads left incomplete).
  bucket:
    image: minio/mc:latest
    depends_on:
      minio:
        condition: service_healthy
    entrypoint: ["/bin/sh", "-c"]
    command:
      - >-
        mc alias set local http://minio:9000 flyscan flyscan-minio-change-me &&
        mc mb --ignore-existing local/flyscan
    restart: "no"

  # Applies the database migrations and exits (non-zero, with the reason, if it cannot):
  # once per `up`, before any server or worker connects.
  migrate:
    <<: *flyscan
    build:
      context: ..
      dockerfile: deploy/Dockerfile
    command: ["migrate"]
    restart: "no"
    depends_on:
      postgres:
        condition: service_healthy

  server:
    <<: *flyscan
    command: ["serve", "--workers", "0", "--listen", "0.0.0.0:8080"]
    environment:
      <<: *flyscan-env
      FLYSCAN_OPERATOR_TOKEN: operator-change-me
      FLYSCAN_SHUTDOWN_GRACE_S: "10"
    ports:
      - "8080:8080"
    volumes:
      - server-data:/var/lib/flyscan
    depends_on:
      migrate:
        condition: service_completed_successfully
      bucket:
        condition: service_completed_successfully
    # /readyz answers 200 when the database and the object store do (bash's /dev/tcp: the
    # runtime image has no curl).
    healthcheck:
      test:
        - CMD
        - bash
        - -c
        - exec 3<>/dev/tcp/127.0.0.1/8080 && printf 'GET /readyz HTTP/1.0\r\n\r\n' >&3 && head -n1 <&3 | grep -q ' 200 '
      interval: 10s
      timeout: 5s
      retries: 6
      start_period: 10s
    stop_grace_period: 20s

  worker:
    <<: *flyscan
    # Scratch files of the job in hand go to TMPDIR (/tmp in the container).
    command: ["worker", "--concurrency", "1"]
    depends_on:
      migrate:
        condition: service_completed_successfully
      server:
        condition: service_healthy
    deploy:
      replicas: 2
    # A worker finishes the job in hand on SIGTERM; one cut off is taken over by another
    # worker when its lease runs out (30 s), from its last finished stage.
    stop_grace_period: 10m

volumes:
  postgres:
  objects:
  server-data:
