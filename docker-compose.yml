# Lab-server deployment of the seagrass service (see "Deployment" in the README).
#
#   echo "SEAGRASS_SECRET_KEY=$(openssl rand -hex 32)" > .env
#   docker compose up -d --build                   # api + cpu/inference worker
#   docker compose --profile gpu up -d --build     # ... plus the training worker on a GPU
#   docker compose run --rm api seagrass create-user --email you@lab.org --admin --password-stdin
#
# Processes: `migrate` runs the database migrations once and exits; `api` serves the web
# UI and REST API only (SEAGRASS_EMBEDDED_WORKER=never: jobs go to the workers through
# Redis); `worker` takes the cpu (exports) and inference (predict, evaluate) queues;
# `worker-gpu` (profile `gpu`) takes the train queue (CLIP pseudo-labels, SimCLR,
# SeaFeats, SeaCLIP). Without the gpu profile nothing consumes the train queue: training
# jobs wait until a worker for it starts. Uploaded images, model bundles and exports live
# on the `seagrass-data` volume, which every service that touches files mounts.
#
# Kept compatible with docker-compose 1.29 (the `make test` validator): profiles need
# 1.28+, `service_completed_successfully` 1.29+.

x-seagrass-env: &seagrass-env
  SEAGRASS_DATABASE_URL: postgresql+psycopg://seagrass:${SEAGRASS_DB_PASSWORD:-seagrass}@postgres:5432/seagrass
  SEAGRASS_BROKER_URL: redis://redis:6379/0
  SEAGRASS_DATA_DIR: /data
  SEAGRASS_STORAGE_DIR: /data/files
  SEAGRASS_SECRET_KEY: ${SEAGRASS_SECRET_KEY:?set SEAGRASS_SECRET_KEY (e.g. openssl rand -hex 32) in .env}
  SEAGRASS_PUBLIC_URL: ${SEAGRASS_PUBLIC_URL:-http://localhost:8000}
  SEAGRASS_COOKIE_SECURE: ${SEAGRASS_COOKIE_SECURE:-false}
  SEAGRASS_LOG_LEVEL: ${SEAGRASS_LOG_LEVEL:-INFO}
  PYTHONUNBUFFERED: "1"

x-seagrass-service: &seagrass-service
  build:
    context: .
  image: seagrass:latest
  restart: unless-stopped
  volumes:
    - seagrass-data:/data
  depends_on:
    postgres:
      condition: service_healthy
    redis:
      condition: service_healthy
    migrate:
      condition: service_completed_successfully

services:
  migrate:
    build:
      context: .
    image: seagrass:latest
    command: ["seagrass", "db", "upgrade"]
    environment:
      <<: *seagrass-env
    restart: "no"
    healthcheck:
      disable: true
    depends_on:
      postgres:
        condition: service_healthy

  api:
    <<: *seagrass-service
    command: ["seagrass", "serve", "--host", "0.0.0.0", "--port", "8000", "--no-migrate"]
    environment:
      <<: *seagrass-env
      # Workers run as their own services; the API only enqueues.
      SEAGRASS_EMBEDDED_WORKER: never
      # Torch threads for REST inference in the API process (POST /api/v1/predict).
      SEAGRASS_API_TORCH_THREADS: ${SEAGRASS_API_TORCH_THREADS:-2}
      OMP_NUM_THREADS: ${SEAGRASS_API_TORCH_THREADS:-2}
    ports:
      - "${SEAGRASS_HTTP_PORT:-8000}:8000"
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=3)"]
      interval: 15s
      timeout: 5s
      retries: 5
      start_period: 30s

  worker:
    <<: *seagrass-service
    command: ["seagrass", "worker", "--queues", "cpu,inference", "--concurrency", "${SEAGRASS_WORKER_CONCURRENCY:-2}", "--hostname", "cpu@%h"]
    environment:
      <<: *seagrass-env
      # Per worker process: concurrency x threads should not exceed the cores.
      SEAGRASS_WORKER_TORCH_THREADS: ${SEAGRASS_WORKER_TORCH_THREADS:-2}
      OMP_NUM_THREADS: ${SEAGRASS_WORKER_TORCH_THREADS:-2}
    healthcheck:
      disable: true

  worker-gpu:
    <<: *seagrass-service
    profiles: ["gpu"]
    build:
      context: .
      args:
        TORCH_INDEX_URL: ${SEAGRASS_TORCH_CUDA_INDEX:-https://download.pytorch.org/whl/cu128}
    image: seagrass:gpu
    # One training at a time per GPU; the trainers pick CUDA when it is present.
    command: ["seagrass", "worker", "--queues", "train", "--concurrency", "1", "--hostname", "gpu@%h"]
    environment:
      <<: *seagrass-env
      # Data loading and augmentation threads beside the GPU.
      SEAGRASS_WORKER_TORCH_THREADS: ${SEAGRASS_GPU_WORKER_TORCH_THREADS:-4}
      OMP_NUM_THREADS: ${SEAGRASS_GPU_WORKER_TORCH_THREADS:-4}
      # CLIP weights for pseudo-labelling: an open_clip tag, or a checkpoint file on the
      # data volume (e.g. /data/clip/ViT-B-32.pt) for servers without internet.
      SEAGRASS_CLIP_MODEL: ${SEAGRASS_CLIP_MODEL:-ViT-B-32}
      SEAGRASS_CLIP_PRETRAINED: ${SEAGRASS_CLIP_PRETRAINED:-openai}
    healthcheck:
      disable: true
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]

  redis:
    image: redis:7
    # The queue holds job messages only (job state is in PostgreSQL); AOF keeps queued
    # jobs across a Redis restart.
    command: ["redis-server", "--appendonly", "yes", "--save", ""]
    restart: unless-stopped
    volumes:
      - redis-data:/data
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 10s
      timeout: 3s
      retries: 5

  postgres:
    image: postgres:15
    restart: unless-stopped
    environment:
      POSTGRES_USER: seagrass
      POSTGRES_PASSWORD: ${SEAGRASS_DB_PASSWORD:-seagrass}
      POSTGRES_DB: seagrass
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U seagrass -d seagrass"]
      interval: 10s
      timeout: 3s
      retries: 5

volumes:
  pgdata:
  redis-data:
  seagrass-data:
