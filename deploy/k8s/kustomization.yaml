# kubectl apply -k deploy/k8s   (after creating the pnp-token Secret; see secret.example.yaml)
# Point `images:` at wherever the nodes get pnp:local from (a registry, or `docker save` +
# `ctr -n k8s.io images import` on each node).
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: pnp
resources:
  - namespace.yaml
  - discriminator.yaml
  - learner.yaml
  - actor.yaml
images:
  - name: pnp              # the image pnp:local
    newName: pnp           # e.g. registry.example/pnp
    newTag: local
