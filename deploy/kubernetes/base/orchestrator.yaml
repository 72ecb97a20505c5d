# The orchestrator: curriculum, actor registry, run status (`legnav status --addr`), the
# dashboard and /metrics. Its state file lives on a small volume so a rescheduled pod keeps
# the curriculum; Recreate, so two never write it at once.
apiVersion: v1
kind: Service
metadata:
  name: legnav-orchestrator
  labels:
    app.kubernetes.io/name: legnav-orchestrator
spec:
  selector:
    app.kubernetes.io/name: legnav-orchestrator
  ports:
    - name: grpc
      port: 50052
      targetPort: grpc
    - name: http
      port: 9200
      targetPort: http
---
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: legnav-orchestrator-state
spec:
  accessModes: ["ReadWriteOnce"]
  resources:
    requests:
      storage: 1Gi
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: legnav-orchestrator
spec:
  replicas: 1
  strategy:
    type: Recreate
  selector:
    matchLabels:
      app.kubernetes.io/name: legnav-orchestrator
  template:
    metadata:
      labels:
        app.kubernetes.io/name: legnav-orchestrator
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9200"
        prometheus.io/path: /metrics
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        fsGroup: 10001
      containers:
        - name: orchestrator
          image: legnav
          args:
            - orchestrator
            - --config=/etc/legnav/preset.toml
            - --run-dir=/data/orchestrator
            - --listen=0.0.0.0:50052
            - --learner=http://legnav-learner:50051
            - --metrics-addr=0.0.0.0:9200
            - --token-file=/etc/legnav-token/token
          env:
            - name: RUST_LOG
              value: info
          ports:
            - name: grpc
              containerPort: 50052
            - name: http
              containerPort: 9200
          readinessProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 5
          livenessProbe:
            httpGet:
              path: /healthz
              port: http
            initialDelaySeconds: 10
            periodSeconds: 10
          resources:
            requests:
              cpu: 500m
              memory: 512Mi
            limits:
              memory: 2Gi
          volumeMounts:
            - name: state
              mountPath: /data
            - name: preset
              mountPath: /etc/legnav
              readOnly: true
            - name: token
              mountPath: /etc/legnav-token
              readOnly: true
      volumes:
        - name: state
          persistentVolumeClaim:
            claimName: legnav-orchestrator-state
        - name: preset
          configMap:
            name: legnav-preset
        - name: token
          secret:
            secretName: legnav-token
