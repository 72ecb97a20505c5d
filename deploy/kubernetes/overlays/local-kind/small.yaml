apiVersion: apps/v1
kind: Deployment
metadata:
  name: legnav-actor
spec:
  template:
    spec:
      containers:
        - name: actor
          imagePullPolicy: IfNotPresent
          resources:
            requests:
              cpu: 500m
              memory: 256Mi
            limits:
              cpu: "1"
              memory: 1Gi
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: legnav-learner
spec:
  template:
    spec:
      containers:
        - name: learner
          imagePullPolicy: IfNotPresent
          resources:
            requests:
              cpu: "1"
              memory: 1Gi
            limits:
              memory: 4Gi
  volumeClaimTemplates:
    - metadata:
        name: run
      spec:
        accessModes: ["ReadWriteOnce"]
        resources:
          requests:
            storage: 2Gi
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: legnav-orchestrator
spec:
  template:
    spec:
      containers:
        - name: orchestrator
          imagePullPolicy: IfNotPresent
