# A kind (or minikube) cluster on a laptop: the smoke-sized preset, two small actors, the
# image loaded into the cluster by hand (`kind load docker-image legnav:dev`), and a
# development token generated here. Never use this token anywhere that matters.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../../base
images:
  - name: ghcr.io/legnav/legnav
    newName: legnav
    newTag: dev
configMapGenerator:
  - name: legnav-preset
    behavior: replace
    files:
      - preset.toml
secretGenerator:
  - name: legnav-token
    literals:
      - token=local-kind-development-token
replicas:
  - name: legnav-actor
    count: 2
patches:
  - path: small.yaml
