# API keys (comma-separated; empty = no auth). Set real keys without committing them:
#   kubectl create secret generic llmi3d-api-keys --from-literal=LLMI3D_API_KEYS=key1,key2 \
#     --dry-run=client -o yaml | kubectl apply -f -
apiVersion: v1
kind: Secret
metadata:
  name: llmi3d-api-keys
  labels:
    app.kubernetes.io/name: llmi3d
type: Opaque
stringData:
  LLMI3D_API_KEYS: ""
