# The platform as a lab service: MLflow tracking server (PostgreSQL backend store, artifacts
# on a volume), a Ray head, scalable Ray workers and the nightly scheduler.
#   cp docker/.env.example docker/.env      # then edit passwords and binds
#   docker build -f docker/Dockerfile -t mdt-platform:cpu .
#   docker compose -f docker/compose.yaml up -d --scale ray-worker=4
# MLflow UI: http://127.0.0.1:5000 (bound to localhost unless MLFLOW_BIND_ADDRESS says otherwise).
# Ray's client port (10001) and dashboard (8265, whose job submission runs any code, without a
# login) bind to localhost whatever MLFLOW_BIND_ADDRESS is; only RAY_BIND_ADDRESS opens them.
# Run a pipeline on the cluster from the host or any container:
#   docker compose -f docker/compose.yaml run --rm client \
#     python -m platform.pipeline pipelines/nightly.yaml

x-platform: &platform
  image: ${MDT_IMAGE:-mdt-platform:cpu}
  restart: unless-stopped
  environment: &platform-env
    MLFLOW_TRACKING_URI: http://mlflow:5000
    RAY_ADDRESS: ray://ray-head:10001
    RAY_HEAD_ADDRESS: ray-head:6379
  volumes:
    - runs:/opt/mdt/runs
    - data:/opt/mdt/data

services:
  postgres:
    image: postgres:16.6-bookworm
    restart: unless-stopped
    environment:
      POSTGRES_USER: ${POSTGRES_USER:-mlflow}
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD in docker/.env (see docker/.env.example)}
      POSTGRES_DB: ${POSTGRES_DB:-mlflow}
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U ${POSTGRES_USER:-mlflow} -d ${POSTGRES_DB:-mlflow}"]
      interval: 5s
      timeout: 5s
      retries: 20

  mlflow:
    <<: *platform
    command: ["mlflow"]
    environment:
      POSTGRES_USER: ${POSTGRES_USER:-mlflow}
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD in docker/.env (see docker/.env.example)}
      POSTGRES_DB: ${POSTGRES_DB:-mlflow}
      MLFLOW_WORKERS: "2"
      MLFLOW_ALLOWED_HOSTS: ${MLFLOW_ALLOWED_HOSTS:-mlflow,mlflow:5000,localhost,localhost:5000,127.0.0.1,127.0.0.1:5000}
    volumes:
      - mlartifacts:/mlartifacts
    ports:
      - "${MLFLOW_BIND_ADDRESS:-127.0.0.1}:${MLFLOW_PORT:-5000}:5000"
    depends_on:
      postgres:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "curl", "-fsS", "http://localhost:5000/health"]
      interval: 10s
      timeout: 5s
      retries: 30

  ray-head:
    <<: *platform
    command: ["ray-head"]
    environment:
      <<: *platform-env
      RAY_HEAD_CPUS: ${RAY_HEAD_CPUS:-0}
    ports:
      # remote code execution for whoever reaches them: localhost only, unless RAY_BIND_ADDRESS
      # is set on purpose (a firewalled cluster network); containers use ray://ray-head:10001
      - "${RAY_BIND_ADDRESS:-127.0.0.1}:10001:10001"   # Ray client (ray://)
      - "${RAY_BIND_ADDRESS:-127.0.0.1}:8265:8265"     # Ray dashboard / job submission
    shm_size: 2gb

  ray-worker:
    <<: *platform
    command: ["ray-worker"]
    environment:
      <<: *platform-env
      RAY_WORKER_CPUS: ${RAY_WORKER_CPUS:-}
    depends_on: [ray-head]
    shm_size: 2gb
    deploy:
      replicas: ${RAY_WORKERS:-2}

  ray-worker-gpu:
    <<: *platform
    image: ${MDT_CUDA_IMAGE:-mdt-platform:cuda}
    command: ["ray-worker"]
    profiles: [gpu]
    depends_on: [ray-head]
    shm_size: 8gb
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: all
              capabilities: [gpu]

  scheduler:
    <<: *platform
    command: ["scheduler"]
    environment:
      <<: *platform-env
      PIPELINE: ${PIPELINE:-pipelines/nightly.yaml}
      SCHEDULE_AT: ${SCHEDULE_AT:-02:00}
    depends_on:
      mlflow:
        condition: service_healthy
      ray-head:
        condition: service_started

  client:
    <<: *platform
    restart: "no"
    profiles: [client]
    command: ["python", "-m", "platform.pipeline", "--help"]

volumes:
  pgdata:
  mlartifacts:
  runs:
  data:
