# docker compose up --build   ->   http://127.0.0.1:8000/ (demo), /docs (API), /metrics
# Air-gapped / no Docker Hub: BASE_IMAGE, TORCH_INDEX_URL, TORCH_WHEEL_DIR, PIP_INDEX_URL (and
# DETECTOR_DIR, the 2D detector's folder) from the environment become the Dockerfile's build args
# (docs/DEPLOY.md).
services:
  llmi3d:
    build:
      context: .
      args:
        BASE_IMAGE: ${BASE_IMAGE:-python:3.11-slim}
        TORCH_INDEX_URL: ${TORCH_INDEX_URL:-https://download.pytorch.org/whl/cpu}
        TORCH_WHEEL_DIR: ${TORCH_WHEEL_DIR:-}
        PIP_INDEX_URL: ${PIP_INDEX_URL:-https://pypi.org/simple}
        DETECTOR_DIR: ${DETECTOR_DIR:-}
    image: ${LLMI3D_IMAGE:-llmi3d:latest}
    ports:
      - "127.0.0.1:${LLMI3D_HOST_PORT:-8000}:8000"
    environment:
      LLMI3D_MODEL: default
      LLMI3D_MAX_BATCH_SIZE: "8"
      LLMI3D_MAX_WAIT_MS: "5"
      LLMI3D_MAX_QUEUE: "256"
      LLMI3D_REQUEST_TIMEOUT_S: "30"
      LLMI3D_DRAIN_TIMEOUT_S: "30"
      LLMI3D_MAX_IMAGE_BYTES: "20971520"
      LLMI3D_MAX_IMAGE_PIXELS: "40000000"
      LLMI3D_MAX_PROMPT_CHARS: "2000"
      LLMI3D_THREADS: "0"
      LLMI3D_API_KEYS: ${LLMI3D_API_KEYS:-}
      LLMI3D_LOG_LEVEL: info
    # uvicorn waits up to drain_timeout_s for HTTP requests, then the worker drains for up to
    # drain_timeout_s more: give docker stop longer than both before it sends SIGKILL.
    stop_grace_period: 75s
    read_only: true
    tmpfs:
      - /tmp
    restart: unless-stopped
