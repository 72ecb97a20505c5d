# LegNav training on Kubernetes: one learner (StatefulSet, its run directory on a persistent
# volume), one orchestrator (Deployment + Service, its state on a small volume), and a
# Deployment of actors to scale. All roles talk gRPC and present the run token from the
# Secret `legnav-token` (key `token`), which the overlays provide or the operator creates;
# a NetworkPolicy admits traffic to them from their own namespace only (`overlays/mtls` adds
# mutual TLS on top).
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
labels:
  - pairs:
      app.kubernetes.io/part-of: legnav
    includeSelectors: false
resources:
  - learner.yaml
  - orchestrator.yaml
  - actors.yaml
  - networkpolicy.yaml
configMapGenerator:
  # The training preset every role reads (a copy of service/presets/sac.toml, checked equal by
  # cli/tests/deploy.rs). Replace it in an overlay to train something else.
  - name: legnav-preset
    files:
      - preset.toml
images:
  - name: legnav
    newName: ghcr.io/legnav/legnav
    newTag: "0.1.0"
