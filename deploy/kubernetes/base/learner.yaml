# The learner: the only trainable copy of the model, its replay and checkpoints. One replica;
# its run directory lives on the volume, so a rescheduled pod resumes from the last
# checkpoint (`--resume` starts fresh when there is none yet).
apiVersion: v1
kind: Service
metadata:
  name: legnav-learner
  labels:
    app.kubernetes.io/name: legnav-learner
spec:
  selector:
    app.kubernetes.io/name: legnav-learner
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
    - name: metrics
      port: 9100
      targetPort: metrics
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: legnav-learner
spec:
  serviceName: legnav-learner
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: legnav-learner
  template:
    metadata:
      labels:
        app.kubernetes.io/name: legnav-learner
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9100"
        prometheus.io/path: /metrics
    spec:
      terminationGracePeriodSeconds: 120 # the final checkpoint on SIGTERM
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        fsGroup: 10001
      containers:
        - name: learner
          image: legnav
          args:
            - learner
            - --config=/etc/legnav/preset.toml
            - --run-dir=/data/run
            - --resume
            - --listen=0.0.0.0:50051
            - --metrics-addr=0.0.0.0:9100
            - --transport=grpc
            - --orchestrator=http://legnav-orchestrator:50052
            - --token-file=/etc/legnav-token/token
          env:
            - name: RUST_LOG
              value: info
          ports:
            - name: grpc
              containerPort: 50051
            - name: metrics
              containerPort: 9100
          readinessProbe:
            httpGet:
              path: /readyz
              port: metrics
            periodSeconds: 5
          livenessProbe:
            httpGet:
              path: /healthz
              port: metrics
            initialDelaySeconds: 30
            periodSeconds: 10
            failureThreshold: 6
          resources:
            requests:
              cpu: "4"
              memory: 16Gi
            limits:
              memory: 32Gi
          volumeMounts:
            - name: run
              mountPath: /data
            - name: preset
              mountPath: /etc/legnav
              readOnly: true
            - name: token
              mountPath: /etc/legnav-token
              readOnly: true
      volumes:
        - name: preset
          configMap:
            name: legnav-preset
        - name: token
          secret:
            secretName: legnav-token
  volumeClaimTemplates:
    - metadata:
        name: run
      spec:
        accessModes: ["ReadWriteOnce"]
        resources:
          requests:
            storage: 50Gi
