# Actors: the preset's envs per actor and chunk steps (256 × 16 for `sac`), batched CPU
# inference, chunks to the learner over gRPC. Scale with
# `kubectl scale deployment/legnav-actor --replicas=N`; each new actor registers, gets an id
# and the newest weights, and the learner's rate limiter keeps the samples-per-insert ratio
# (more actors wait longer for their acks instead of changing what is learned).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: legnav-actor
spec:
  replicas: 8
  selector:
    matchLabels:
      app.kubernetes.io/name: legnav-actor
  template:
    metadata:
      labels:
        app.kubernetes.io/name: legnav-actor
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9300"
        prometheus.io/path: /metrics
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
      affinity:
        podAntiAffinity:
          # Spread actors over nodes: they are CPU-bound and compete for the same cores.
          preferredDuringSchedulingIgnoredDuringExecution:
            - weight: 100
              podAffinityTerm:
                topologyKey: kubernetes.io/hostname
                labelSelector:
                  matchLabels:
                    app.kubernetes.io/name: legnav-actor
      containers:
        - name: actor
          image: legnav
          args:
            - actor
            - --learner=http://legnav-learner:50051
            - --orchestrator=http://legnav-orchestrator:50052
            - --config=/etc/legnav/preset.toml
            - --transport=grpc
            - --connect-timeout=600
            - --metrics-addr=0.0.0.0:9300
            - --token-file=/etc/legnav-token/token
          env:
            - name: RUST_LOG
              value: info
            - name: RAYON_NUM_THREADS
              value: "2"
          ports:
            - name: metrics
              containerPort: 9300
          readinessProbe:
            httpGet:
              path: /readyz
              port: metrics
            periodSeconds: 10
          livenessProbe:
            httpGet:
              path: /healthz
              port: metrics
            initialDelaySeconds: 10
            periodSeconds: 10
          resources:
            # Sized from `legnav bench sim` and `legnav bench learner` (docs/cluster.md).
            requests:
              cpu: "2"
              memory: 1Gi
            limits:
              cpu: "2"
              memory: 2Gi
          volumeMounts:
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
