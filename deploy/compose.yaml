# A small farm on one host: PostgreSQL (the queue of record), one API node, two workers, and one
# volume as the shared store every process reaches. From the repository root:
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
    HAIRBAKE_STORE: file:///store
    HAIRBAKE_LEASE: "30"
  volumes:
    - store:/store
  depends_on:
    postgres:
      condition: service_healthy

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
  store:
