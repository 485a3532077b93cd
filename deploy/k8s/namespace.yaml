apiVersion: v1
kind: Namespace
metadata:
  name: pnp
  labels:
    app.kubernetes.io/part-of: pnp
