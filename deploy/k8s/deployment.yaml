# CPU replicas of the image built from the Dockerfile (push it to your registry and set image).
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
          image: llmi3d:latest
          imagePullPolicy: IfNotPresent
          ports:
            - name: http
              containerPort: 8000
          envFrom:
            - configMapRef:
                name: llmi3d-settings
            - secretRef:
                name: llmi3d-api-keys
          resources:
            requests:
              cpu: "2"
              memory: 2Gi
            limits:
              memory: 4Gi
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
            failureThreshold: 24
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
      volumes:
        - name: tmp
          emptyDir:
            sizeLimit: 1Gi
