apiVersion: v1
kind: Service
metadata:
  name: llmi3d
  labels:
    app.kubernetes.io/name: llmi3d
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: llmi3d
  ports:
    - name: http
      port: 80
      targetPort: http
