# Actors: stateless workers on any node, talking gRPC to the learner (shared memory only works on
# one host; see docs/deploy.md). Scale with `kubectl -n pnp scale deploy/actor --replicas=N`.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: actor
  namespace: pnp
  labels:
    app.kubernetes.io/name: pnp-actor
    app.kubernetes.io/part-of: pnp
spec:
  replicas: 4
  selector:
    matchLabels:
      app.kubernetes.io/name: pnp-actor
  strategy:
    type: RollingUpdate
    rollingUpdate: { maxUnavailable: 25%, maxSurge: 25% }
  template:
    metadata:
      labels:
        app.kubernetes.io/name: pnp-actor
        app.kubernetes.io/part-of: pnp
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9103"
        prometheus.io/path: /metrics
    spec:
      securityContext:
        runAsUser: 10001
        runAsGroup: 10001
        runAsNonRoot: true
        fsGroup: 10001
        seccompProfile: { type: RuntimeDefault }
      terminationGracePeriodSeconds: 15
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels:
              app.kubernetes.io/name: pnp-actor
      containers:
        - name: actor
          image: pnp:local
          imagePullPolicy: IfNotPresent
          # --name defaults to the hostname, which is the pod's name
          args:
            - actor
            - --learner=https://learner:50052
            - --tls-ca=/run/tls/ca.crt
            - --transport=grpc
            - --token-file=/run/secrets/pnp_token
            - --metrics-listen=0.0.0.0:9103
            - --log-format=json
          ports:
            - { name: metrics, containerPort: 9103 }
          readinessProbe:
            httpGet: { path: /healthz, port: metrics }
            periodSeconds: 10
          livenessProbe:
            httpGet: { path: /healthz, port: metrics }
            initialDelaySeconds: 30
            periodSeconds: 10
            failureThreshold: 6
          resources:
            requests: { cpu: "1", memory: 512Mi }
            limits: { memory: 2Gi }
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities: { drop: ["ALL"] }
          volumeMounts:
            - { name: token, mountPath: /run/secrets, readOnly: true }
            - { name: tls, mountPath: /run/tls, readOnly: true }
            - { name: tmp, mountPath: /tmp }
      volumes:
        - name: token
          secret: { secretName: pnp-token, defaultMode: 0440, items: [{ key: token, path: pnp_token }] }
        - name: tls
          # Only the CA: an actor serves nothing over TLS.
          secret: { secretName: pnp-tls, defaultMode: 0440, items: [{ key: ca.crt, path: ca.crt }] }
        - name: tmp
          emptyDir: {}
