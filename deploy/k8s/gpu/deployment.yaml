# GPU variant: applied after ../ it replaces the CPU Deployment of the same name (the Service,
# HPA and PDB apply unchanged). One GPU per pod, one model per GPU. The image needs CUDA torch:
#   docker build --build-arg TORCH_INDEX_URL=https://download.pytorch.org/whl/cu126 -t llmi3d:cuda .
apiVersion: apps/v1
kind: Deployment
metadata:
  name: llmi3d
  labels:
    app.kubernetes.io/name: llmi3d
spec:
  replicas: 2
  selector:
    matchLabels:
      app.kubernetes.io/name: llmi3d
      app.kubernetes.io/component: server
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxUnavailable: 0
      maxSurge: 1
  template:
    metadata:
      labels:
        app.kubernetes.io/name: llmi3d
        app.kubernetes.io/component: server
    spec:
      # preStop delay (5 s) + uvicorn's wait for HTTP requests (drain timeout, 30 s) + the
      # worker's drain (30 s) + slack; the kubelet SIGKILLs only after this.
      terminationGracePeriodSeconds: 75
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: llmi3d
          image: llmi3d:cuda
          imagePullPolicy: IfNotPresent
          ports:
            - name: http
              containerPort: 8000
          envFrom:
            - configMapRef:
                name: llmi3d-settings
            - secretRef:
                name: llmi3d-api-keys
          env:
            - name: LLMI3D_DEVICE  # over the ConfigMap's settings
              value: cuda
          resources:
            requests:
              cpu: "4"
              memory: 16Gi
            limits:
              memory: 32Gi
              nvidia.com/gpu: 1  # the NVIDIA device plugin; extended resources go in limits
          # Alive while the model loads; 503 only when loading failed (restart the container).
          livenessProbe:
            httpGet:
              path: /health/live
              port: http
            periodSeconds: 10
            timeoutSeconds: 3
            failureThreshold: 3
          # Ready once the model is loaded and warmed up; 503 again while draining.
          readinessProbe:
            httpGet:
              path: /health/ready
              port: http
            periodSeconds: 5
            timeoutSeconds: 3
            failureThreshold: 1
          startupProbe:
            httpGet:
              path: /health/live
              port: http
            periodSeconds: 5
            failureThreshold: 60  # loading a large model onto the GPU takes longer
          lifecycle:
            # Give the endpoints controller 5 s to take the pod out of the Service, then start
            # the drain (SIGTERM to the server, PID 1): readiness turns 503, intake closes,
            # accepted requests finish. The kubelet's own SIGTERM afterwards changes nothing.
            preStop:
              exec:
                command:
                  - python
                  - -c
                  - "import os, signal, time; time.sleep(5); os.kill(1, signal.SIGTERM)"
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: tmp
              mountPath: /tmp
      nodeSelector:
        nvidia.com/gpu.present: "true"  # the label NVIDIA's GPU feature discovery sets
      tolerations:
        - key: nvidia.com/gpu
          operator: Exists
          effect: NoSchedule
      volumes:
        - name: tmp
          emptyDir:
            sizeLimit: 1Gi
