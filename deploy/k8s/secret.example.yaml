# The token every pnp process (and `pnp ctl`) presents: `authorization: Bearer <token>`.
# A template: do not apply it as it is. Make the real one with
#   kubectl -n pnp create secret generic pnp-token --from-file=token=path/to/token
# (or replace the value below and keep the file out of version control).
apiVersion: v1
kind: Secret
metadata:
  name: pnp-token
  namespace: pnp
  labels:
    app.kubernetes.io/part-of: pnp
type: Opaque
stringData:
  token: CHANGE-ME
