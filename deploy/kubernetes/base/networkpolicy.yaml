# Ingress to the LegNav pods only from pods of their own namespace: the roles' gRPC ports,
# /metrics and the learner's and orchestrator's dashboards are not reachable from outside it
# (a Prometheus elsewhere needs its own rule, or `kubectl port-forward`). Egress stays open:
# the roles only dial each other. Takes effect where the cluster's network plugin enforces
# NetworkPolicy (Calico, Cilium, …; kind's default kindnet does too since v0.24).
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: legnav-same-namespace-only
spec:
  podSelector:
    matchExpressions:
      - key: app.kubernetes.io/name
        operator: In
        values: [legnav-learner, legnav-orchestrator, legnav-actor]
  policyTypes:
    - Ingress
  ingress:
    - from:
        - podSelector: {}
