# A small farm on one host: PostgreSQL (the queue of record), one API node, two workers, and
# MinIO as the S3-compatible shared store (bakes, input copies, frames) every process reaches;
# each hairbake container caches what it reads from it in its own --data. From the repository root:
#   echo "a-token-of-at-least-16-characters" > deploy/token && chmod 644 deploy/token
# (compose mounts a file secret with its owner and mode on the host, and the containers run as
# uid 10001: keep the file in a directory only you can enter instead of making it 0600).
#   docker compose -f deploy/compose.yaml up --build
# then POST bakes to http://localhost:8080 with `Authorization: Bearer <token>`.
name: hairbake

x-hairbake: &hairbake
  build:
    context: ..
    dockerfile: deploy/Dockerfile
  image: hairbake:latest
  restart: on-failure
  stop_grace_period: 30s
  environment: &env
    HAIRBAKE_DATABASE: postgres://hairbake:hairbake@postgres:5432/hairbake
    HAIRBAKE_STORE: s3://hairbake/farm
    HAIRBAKE_LEASE: "30"
    # The S3 settings of the store, read as the AWS tools read them.
    AWS_ENDPOINT_URL: http://objects:9000
    AWS_ALLOW_HTTP: "true"
    AWS_REGION: us-east-1
    AWS_ACCESS_KEY_ID: hairbake
    AWS_SECRET_ACCESS_KEY: hairbake-objects
  depends_on:
    postgres:
      condition: service_healthy
    bucket:
      condition: service_completed_successfully

services:
  postgres:
    image: postgres:15
    environment:
      POSTGRES_USER: hairbake
      POSTGRES_PASSWORD: hairbake
      POSTGRES_DB: hairbake
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD", "pg_isready", "-U", "hairbake"]
      interval: 2s
      timeout: 2s
      retries: 30

  objects:
    image: minio/minio
    command: ["server", "/data"]
    environment:
      MINIO_ROOT_USER: hairbake
      MINIO_ROOT_PASSWORD: hairbake-objects
    volumes:
      - objects:/data
    healthcheck:
      test: ["CMD", "mc", "ready", "local"]
      interval: 2s
      timeout: 2s
      retries: 30

  # Makes the bucket once, then exits.
  bucket:
    image: minio/mc
    entrypoint: ["sh", "-c", "mc alias set farm http://objects:9000 hairbake hairbake-objects && mc mb --ignore-existing farm/hairbake"]
    depends_on:
      objects:
        condition: service_healthy

  api:
    <<: *hairbake
    command: ["serve", "--workers", "0", "--token-file", "/run/secrets/token"]
    environment:
      <<: *env
      HAIRBAKE_ADDR: 0.0.0.0:8080
    ports:
      - "8080:8080"
    secrets:
      - token

  worker:
    <<: *hairbake
    command: ["worker", "--metrics-addr", "0.0.0.0:9090"]
    deploy:
      replicas: 2

secrets:
  token:
    file: ./token

volumes:
  pgdata:
  objects:
