# The learner: its certificate, key and the CA from `legnav-tls`; its peers over https (the
# `test` ops fail the build if the base's argument order ever changes). The key is readable by
# the pod's group only (fsGroup 10001, the user the roles run as).
- op: add
  path: /spec/template/spec/containers/0/args/-
  value: --tls-ca=/etc/legnav-tls/ca.crt
- op: add
  path: /spec/template/spec/containers/0/args/-
  value: --tls-cert=/etc/legnav-tls/tls.crt
- op: add
  path: /spec/template/spec/containers/0/args/-
  value: --tls-key=/etc/legnav-tls/tls.key
- op: test
  path: /spec/template/spec/containers/0/args/7
  value: --orchestrator=http://legnav-orchestrator:50052
- op: replace
  path: /spec/template/spec/containers/0/args/7
  value: --orchestrator=https://legnav-orchestrator:50052
- op: add
  path: /spec/template/spec/containers/0/volumeMounts/-
  value:
    name: tls
    mountPath: /etc/legnav-tls
    readOnly: true
- op: add
  path: /spec/template/spec/volumes/-
  value:
    name: tls
    secret:
      secretName: legnav-tls
      defaultMode: 0440
