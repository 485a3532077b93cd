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
---
# TLS for every gRPC connection between hosts (actors -> learner, learner -> discriminator,
# `pnp ctl` -> learner) and for the probes: one certificate whose names cover the Services and
# `localhost` (the exec probes check each pod's own port), with the CA that signed it. A
# template, like the token above. With cert-manager, a Certificate for these dnsNames makes this
# Secret, ca.crt included. By hand:
#   openssl req -x509 -newkey rsa:3072 -nodes -keyout ca.key -out ca.crt -days 365 -subj /CN=pnp-ca
#   openssl req -newkey rsa:3072 -nodes -keyout tls.key -out tls.csr -subj /CN=pnp
#   printf 'subjectAltName=DNS:learner,DNS:learner.pnp.svc,DNS:discriminator,DNS:discriminator.pnp.svc,DNS:localhost\n' > san
#   openssl x509 -req -in tls.csr -CA ca.crt -CAkey ca.key -CAcreateserial -days 365 -extfile san -out tls.crt
#   kubectl -n pnp create secret generic pnp-tls --type=kubernetes.io/tls \
#     --from-file=tls.crt --from-file=tls.key --from-file=ca.crt
apiVersion: v1
kind: Secret
metadata:
  name: pnp-tls
  namespace: pnp
  labels:
    app.kubernetes.io/part-of: pnp
type: kubernetes.io/tls
stringData:
  tls.crt: CHANGE-ME
  tls.key: CHANGE-ME
  ca.crt: CHANGE-ME
