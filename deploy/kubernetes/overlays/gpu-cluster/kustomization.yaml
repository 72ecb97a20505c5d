# A cluster with GPU nodes: the learner on one (NVIDIA device plugin's `nvidia.com/gpu`),
# the GPU image variant (`--features cuda`) with the learner on `--device cuda:0`, 32 actors.
# The Secret `legnav-token` must exist beforehand:
#   kubectl create secret generic legnav-token --from-file=token=./token
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../../base
images:
  - name: ghcr.io/legnav/legnav
    newName: ghcr.io/legnav/legnav
    newTag: 0.1.0-cuda
replicas:
  - name: legnav-actor
    count: 32
patches:
  - path: learner-gpu.yaml
  # The learner's networks on the GPU (the image is built with `--features cuda`).
  - target:
      kind: StatefulSet
      name: legnav-learner
    patch: |-
      - op: add
        path: /spec/template/spec/containers/0/args/-
        value: --device=cuda:0
