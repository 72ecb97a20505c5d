# Prometheus scrape configuration for LegNav runs.
#
# Every LegNav process serves the Prometheus text format on GET /metrics (`--metrics-addr`):
# the learner (with the orchestrator embedded) and each actor. On one host, `legnav train
# --metrics-addr 127.0.0.1:9464` puts the learner on 9464 and actor i on 9465 + i. (Pod
# discovery for clusters comes with the Kubernetes manifests; Debian's Prometheus build has no
# kubernetes_sd, so it is not in this file.)
global:
  scrape_interval: 5s
  evaluation_interval: 15s

scrape_configs:
  # One host: a learner and four actors from `legnav train --metrics-addr 127.0.0.1:9464`.
  - job_name: legnav-local
    static_configs:
      - targets: ["127.0.0.1:9464"]
        labels: { role: learner }
      - targets: ["127.0.0.1:9465", "127.0.0.1:9466", "127.0.0.1:9467", "127.0.0.1:9468"]
        labels: { role: actor }
