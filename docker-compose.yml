# Harvest as a service: Prefect server on PostgreSQL, an S3-compatible object store, a process
# worker built from ./Dockerfile, and two one-shot jobs (buckets, deployment registration).
#
#   docker compose up -d --build
#   UI and API: http://127.0.0.1:4200   object store: http://127.0.0.1:9000 (console :9001)
#
# Put session directories under s3://harvest-sessions/ (HARVEST_SESSIONS_ROOT); the scheduled
# scan-sessions deployment harvests new or changed ones into s3://harvest-store/ (HARVEST_STORE_URI).
# Override credentials and the schedule in a .env file beside this one (see the ${...} below).
name: harvest

x-analytics-off: &analytics-off
  PREFECT_SERVER_ANALYTICS_ENABLED: "false"
  DO_NOT_TRACK: "1"

x-harvest-env: &harvest-env
  <<: *analytics-off
  PREFECT_API_URL: http://prefect-server:4200/api
  HARVEST_S3_ENDPOINT: http://object-store:9000
  AWS_ACCESS_KEY_ID: ${HARVEST_S3_ACCESS_KEY:-harvest}
  AWS_SECRET_ACCESS_KEY: ${HARVEST_S3_SECRET_KEY:-harvest-secret}
  AWS_DEFAULT_REGION: us-east-1
  HARVEST_SESSIONS_ROOT: ${HARVEST_SESSIONS_ROOT:-s3://harvest-sessions}
  HARVEST_STORE_URI: ${HARVEST_STORE_URI:-s3://harvest-store}
  # The torch device of the stages (cpu, cuda, cuda:1); empty: CUDA when the worker has it.
  HARVEST_DEVICE: ${HARVEST_DEVICE:-}

x-harvest-image: &harvest-image
  image: harvest-worker:0.1.0
  build:
    context: .
    dockerfile: Dockerfile

services:
  postgres:
    image: postgres:16.10-bookworm
    restart: unless-stopped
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
      retries: 20
      start_period: 10s

  prefect-server:
    image: prefecthq/prefect:3.9.4-python3.11
    restart: unless-stopped
    command: ["prefect", "server", "start", "--host", "0.0.0.0", "--port", "4200"]
    environment:
      <<: *analytics-off
      PREFECT_API_DATABASE_CONNECTION_URL: postgresql+asyncpg://prefect:${POSTGRES_PASSWORD:-prefect}@postgres:5432/prefect
      PREFECT_UI_API_URL: ${PREFECT_UI_API_URL:-http://127.0.0.1:4200/api}
    ports:
      - "127.0.0.1:4200:4200"
    depends_on:
      postgres:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:4200/api/health', timeout=5)"]
      interval: 10s
      timeout: 10s
      retries: 30
      start_period: 30s

  object-store:
    image: quay.io/minio/minio:RELEASE.2025-09-07T16-13-09Z
    restart: unless-stopped
    command: ["server", "/data", "--console-address", ":9001"]
    environment:
      MINIO_ROOT_USER: ${HARVEST_S3_ACCESS_KEY:-harvest}
      MINIO_ROOT_PASSWORD: ${HARVEST_S3_SECRET_KEY:-harvest-secret}
    volumes:
      - object-data:/data
    ports:
      - "127.0.0.1:9000:9000"
      - "127.0.0.1:9001:9001"
    healthcheck:
      test: ["CMD", "mc", "ready", "local"]
      interval: 5s
      timeout: 5s
      retries: 20
      start_period: 5s

  # One-shot: the buckets of HARVEST_SESSIONS_ROOT and HARVEST_STORE_URI (idempotent).
  create-buckets:
    <<: *harvest-image
    restart: "no"
    command: ["python", "deploy/create_buckets.py", "${HARVEST_SESSIONS_ROOT:-s3://harvest-sessions}", "${HARVEST_STORE_URI:-s3://harvest-store}"]
    environment:
      <<: *harvest-env
    depends_on:
      object-store:
        condition: service_healthy

  # One-shot: the work pool and the deployments of prefect.yaml, with the scan schedule.
  register-deployments:
    <<: *harvest-image
    restart: "no"
    command: ["bash", "deploy/register.sh"]
    environment:
      <<: *harvest-env
      HARVEST_SCAN_CRON: ${HARVEST_SCAN_CRON:-*/15 * * * *}
    depends_on:
      prefect-server:
        condition: service_healthy

  worker:
    <<: *harvest-image
    restart: unless-stopped
    command: ["prefect", "worker", "start", "--pool", "harvest", "--type", "process", "--with-healthcheck"]
    environment:
      <<: *harvest-env
      HARVEST_PROJECT_DIR: /opt/harvest
      HARVEST_CACHE: /home/harvest/.cache/harvest
      # Each flow run the worker starts claims its share of the worker's cores (harvest_tasks/claims.py):
      # runs at once split the cores instead of each taking all of them.
      HARVEST_SHARE_CORES: "1"
      PREFECT_WORKER_WEBSERVER_PORT: "8080"
    volumes:
      - model-cache:/home/harvest/.cache/harvest
    depends_on:
      prefect-server:
        condition: service_healthy
      create-buckets:
        condition: service_completed_successfully
      register-deployments:
        condition: service_completed_successfully
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8080/health', timeout=5)"]
      interval: 15s
      timeout: 10s
      retries: 5
      start_period: 30s

volumes:
  postgres-data:
  object-data:
  model-cache:  # the 2D models (`harvest models pull`), kept across worker restarts
