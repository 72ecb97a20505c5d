# Mutual TLS between all roles, on top of the token: every role gets a certificate, its key
# and the cluster CA from the Secret `legnav-tls` (keys `ca.crt`, `tls.crt`, `tls.key`: what
# cert-manager writes), every server requires client certificates signed by that CA, and every
# peer address is `https://`. The certificate's names must cover the Service names
# (legnav-learner, legnav-orchestrator). Create both Secrets beforehand, e.g.
#   kubectl create secret generic legnav-token --from-file=token=./token
#   kubectl create secret generic legnav-tls --from-file=ca.crt --from-file=tls.crt --from-file=tls.key
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../../base
patches:
  - target:
      kind: StatefulSet
      name: legnav-learner
    path: tls-learner.yaml
  - target:
      kind: Deployment
      name: legnav-orchestrator
    path: tls-orchestrator.yaml
  - target:
      kind: Deployment
      name: legnav-actor
    path: tls-actor.yaml
