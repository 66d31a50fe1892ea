# PostgreSQL + the coordinator + 2 workers, each its own container (docker compose up --build).
#   API:    http://127.0.0.1:8000/api/v1   (team token: `docker compose logs coordinator`, or
#           docker compose exec coordinator cat /var/lib/ccert/client.json)
#   Zenoh:  the coordinator's in-process router on tcp/coordinator:7447 (the compose network
#           only; for workers elsewhere publish 7447 and use router-site.json5, README.md)
name: ccert

x-ccert-image: &ccert-image
  build:
    context: ..
    dockerfile: deploy/Dockerfile
  image: ccert:local

services:
  postgres:
    image: postgres:15
    environment:
      POSTGRES_USER: ccert
      POSTGRES_PASSWORD: ccert
      POSTGRES_DB: ccert
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U ccert -d ccert"]
      interval: 2s
      timeout: 3s
      retries: 30

  coordinator:
    <<: *ccert-image
    command: ["ccert", "serve", "--host", "0.0.0.0", "--http-port", "8000",
              "--database-url", "postgresql+psycopg://ccert:ccert@postgres:5432/ccert",
              "--upgrade", "--zenoh-listen", "tcp/0.0.0.0:7447", "--workers", "0",
              "--deployment", "compose", "--data-dir", "/var/lib/ccert"]
    ports:
      - "127.0.0.1:8000:8000"
    volumes:
      - coordinator-data:/var/lib/ccert
    depends_on:
      postgres:
        condition: service_healthy
    # SIGTERM: clean shutdown (dispatcher stopped, Zenoh closed) within the grace period
    stop_grace_period: 60s

  worker:
    <<: *ccert-image
    # the worker id defaults to <container hostname>-<pid>: unique per replica
    command: ["ccert", "worker", "--connect", "tcp/coordinator:7447",
              "--deployment", "compose"]
    init: true  # reaps the compute pool's processes (--concurrency > 1)
    depends_on:
      - coordinator
    deploy:
      replicas: 2
    # SIGTERM: the current job is finished (10 s grace) or released
    stop_grace_period: 30s

volumes:
  pgdata: {}
  coordinator-data: {}
