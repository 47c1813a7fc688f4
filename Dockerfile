# LLMI3D grounding service: CPU image with the shipped default model.
#   docker build -t llmi3d .   &&   docker run -p 8000:8000 llmi3d
# Settings are LLMI3D_* environment variables (see compose.yaml and service/settings.py).
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

WORKDIR /app

# CPU-only torch first, from the PyTorch CPU index, so `pip install .` finds it satisfied and
# never pulls the CUDA build from PyPI. Same pin as the Makefile.
RUN pip install --no-cache-dir --index-url https://download.pytorch.org/whl/cpu torch==2.13.0

COPY pyproject.toml README.md ./
COPY model ./model
COPY service ./service
COPY clients ./clients
# The package itself with its server extra (model/checkpoints/* and service/static/* ship as
# package data); DL3013 takes ".[server]" for an unpinned PyPI name, but it is this directory.
# hadolint ignore=DL3013
RUN pip install --no-cache-dir '.[server]' \
    && groupadd --gid 10001 llmi3d \
    && useradd --create-home --uid 10001 --gid 10001 --shell /usr/sbin/nologin llmi3d

USER 10001:10001
EXPOSE 8000

# Readiness, not liveness: healthy only once the model is loaded and while not draining.
HEALTHCHECK --interval=10s --timeout=3s --start-period=120s --retries=3 \
    CMD ["python", "-c", "import sys, urllib.request; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:8000/health/ready', timeout=2).status == 200 else 1)"]

# SIGTERM (docker stop) drains: queued and running requests finish, then exit 0.
STOPSIGNAL SIGTERM
CMD ["llmi3d", "serve", "--host", "0.0.0.0"]
