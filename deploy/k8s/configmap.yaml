# Server settings (service/settings.py): every key is an LLMI3D_* environment variable.
apiVersion: v1
kind: ConfigMap
metadata:
  name: llmi3d-settings
  labels:
    app.kubernetes.io/name: llmi3d
data:
  LLMI3D_MODEL: default
  LLMI3D_MAX_BATCH_SIZE: "8"
  LLMI3D_MAX_WAIT_MS: "5"
  LLMI3D_MAX_QUEUE: "256"
  LLMI3D_REQUEST_TIMEOUT_S: "30"
  # SIGTERM: uvicorn waits up to this for HTTP requests, then the worker drains up to this more.
  # terminationGracePeriodSeconds in deployment.yaml must exceed the preStop delay + 2x this.
  LLMI3D_DRAIN_TIMEOUT_S: "30"
  LLMI3D_MAX_IMAGE_BYTES: "20971520"
  LLMI3D_MAX_IMAGE_PIXELS: "40000000"
  LLMI3D_MAX_PROMPT_CHARS: "2000"
  LLMI3D_THREADS: "0"
  LLMI3D_LOG_LEVEL: info
