# skelgen4d on Docker: Prefect server on PostgreSQL, a process worker, and optional Dask cluster /
# GPU workers. Run from the repository root (docker/README.md has the walk-through):
#   docker compose -f docker/compose.yaml up -d --build                   # server, database, worker, deployments
#   docker compose -f docker/compose.yaml --profile dask up -d            # + Dask scheduler and workers
#   docker compose -f docker/compose.yaml --profile gpu up -d             # + a GPU worker (NVIDIA toolkit)
# UI: http://127.0.0.1:4200. Data: ${SKELGEN4D_DATA:-../skelgen4d-data} (the repository's skelgen4d-data/), /data in the containers.

x-skelgen4d: &skelgen4d
  image: ${SKELGEN4D_IMAGE:-skelgen4d:cpu}
  build:
    context: ..
    dockerfile: docker/Dockerfile
    args:
      VARIANT: cpu
  entrypoint: ["prefect"]
  volumes:
    - ${SKELGEN4D_DATA:-../skelgen4d-data}:/data
  restart: unless-stopped

x-client-env: &client-env
  PREFECT_API_URL: http://prefect-server:4200/api
  PREFECT_SERVER_ANALYTICS_ENABLED: "false"
  DO_NOT_TRACK: "1"

x-after-server: &after-server
  prefect-server:
    condition: service_healthy

services:
  postgres:
    image: postgres:16-alpine
    environment:
      POSTGRES_USER: prefect
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:-prefect}
      POSTGRES_DB: prefect
    volumes:
      - postgres-data:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U prefect -d prefect"]
      interval: 5s
      timeout: 5s
      retries: 12
    restart: unless-stopped

  prefect-server:
    <<: *skelgen4d
    command: ["server", "start", "--host", "0.0.0.0"]
    environment:
      PREFECT_SERVER_API_HOST: 0.0.0.0
      PREFECT_SERVER_API_PORT: "4200"
      # What the browser calls: the UI is served to the host through the port below.
      PREFECT_UI_API_URL: ${PREFECT_UI_API_URL:-http://127.0.0.1:4200/api}
      PREFECT_API_DATABASE_CONNECTION_URL: postgresql+asyncpg://prefect:${POSTGRES_PASSWORD:-prefect}@postgres:5432/prefect
      PREFECT_SERVER_ANALYTICS_ENABLED: "false"
      PREFECT_SERVER_UI_SHOW_PROMOTIONAL_CONTENT: "false"
      DO_NOT_TRACK: "1"
    ports:
      - "127.0.0.1:4200:4200"   # loopback of the host only; put a proxy with auth in front to share it
    volumes: []
    depends_on:
      postgres:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request as u; u.urlopen('http://127.0.0.1:4200/api/health', timeout=3)"]
      interval: 5s
      timeout: 5s
      retries: 24
      start_period: 20s

  # One-shot: the work pools and the deployments of prefect.yaml (source and data root as /data paths).
  deploy:
    <<: *skelgen4d
    entrypoint: ["sh", "-c"]
    command:
      - >-
        (prefect work-pool inspect skelgen4d-cpu >/dev/null 2>&1 || prefect work-pool create skelgen4d-cpu --type process)
        && prefect --no-prompt deploy --all
    environment:
      <<: *client-env
      SKELGEN4D_SOURCE: ${SKELGEN4D_SOURCE:-/data/zoo}
      SKELGEN4D_DATA_ROOT: ${SKELGEN4D_DATA_ROOT:-/data/dataset}
      SKELGEN4D_DASK_ADDRESS: ${SKELGEN4D_DASK_ADDRESS:-tcp://dask-scheduler:8786}
    depends_on: *after-server
    restart: "no"

  # Runs the runs of pool skelgen4d-cpu (scale out: --scale worker=3).
  worker:
    <<: *skelgen4d
    command: ["worker", "start", "--pool", "skelgen4d-cpu", "--type", "process"]
    environment:
      <<: *client-env
    depends_on: *after-server

  # GPU worker for the skelgen4d-gpu pool (training): image built with VARIANT=cuda.
  worker-gpu:
    <<: *skelgen4d
    image: ${SKELGEN4D_CUDA_IMAGE:-skelgen4d:cuda}
    build:
      context: ..
      dockerfile: docker/Dockerfile
      args:
        VARIANT: cuda
    profiles: ["gpu"]
    command: ["worker", "start", "--pool", "skelgen4d-gpu", "--type", "process"]
    environment:
      <<: *client-env
    depends_on: *after-server
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: all
              capabilities: [gpu]

  # Dask cluster for runs with runner=dask, dask_address=tcp://dask-scheduler:8786 (deployment nightly-dask).
  dask-scheduler:
    <<: *skelgen4d
    profiles: ["dask"]
    entrypoint: ["dask"]
    command: ["scheduler", "--host", "0.0.0.0", "--port", "8786"]
    volumes: []

  dask-worker:
    <<: *skelgen4d
    profiles: ["dask"]
    entrypoint: ["dask"]
    command: ["worker", "tcp://dask-scheduler:8786", "--nworkers", "1", "--nthreads", "1"]
    environment:
      <<: *client-env
      OMP_NUM_THREADS: "1"
    depends_on:
      - dask-scheduler
    deploy:
      replicas: 2

volumes:
  postgres-data:
