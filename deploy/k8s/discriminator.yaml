# The discriminator (AIRL reward nets): one replica with its state on a volume claim.
apiVersion: v1
kind: Service
metadata:
  name: discriminator
  namespace: pnp
  labels:
    app.kubernetes.io/name: pnp-discriminator
    app.kubernetes.io/part-of: pnp
spec:
  selector:
    app.kubernetes.io/name: pnp-discriminator
  ports:
    - { name: grpc, port: 50053, targetPort: grpc, appProtocol: grpc }
    - { name: metrics, port: 9102, targetPort: metrics }
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: discriminator
  namespace: pnp
  labels:
    app.kubernetes.io/name: pnp-discriminator
    app.kubernetes.io/part-of: pnp
spec:
  serviceName: discriminator
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: pnp-discriminator
  template:
    metadata:
      labels:
        app.kubernetes.io/name: pnp-discriminator
        app.kubernetes.io/part-of: pnp
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9102"
        prometheus.io/path: /metrics
    spec:
      securityContext:
        runAsUser: 10001
        runAsGroup: 10001
        runAsNonRoot: true
        fsGroup: 10001
        seccompProfile: { type: RuntimeDefault }
      terminationGracePeriodSeconds: 30
      containers:
        - name: discriminator
          image: pnp:local
          imagePullPolicy: IfNotPresent
          args:
            - discriminator
            - --state=/var/lib/pnp/disc
            - --listen=0.0.0.0:50053
            - --token-file=/run/secrets/pnp_token
            - --tls-cert=/run/tls/tls.crt
            - --tls-key=/run/tls/tls.key
            - --metrics-listen=0.0.0.0:9102
            - --log-format=json
          ports:
            - { name: grpc, containerPort: 50053 }
            - { name: metrics, containerPort: 9102 }
          readinessProbe:
            exec:
              # TLS on the port, which Kubernetes' own gRPC probe cannot speak: the binary's health
              # check, against the certificate's `localhost` name.
              command: ["/usr/local/bin/pnp", "ctl", "--addr=https://localhost:50053", "--tls-ca=/run/tls/ca.crt", "health"]
            periodSeconds: 5
          livenessProbe:
            exec:
              command: ["/usr/local/bin/pnp", "ctl", "--addr=https://localhost:50053", "--tls-ca=/run/tls/ca.crt", "health"]
            initialDelaySeconds: 20
            periodSeconds: 10
            failureThreshold: 6
          resources:
            requests: { cpu: "1", memory: 1Gi }
            limits: { memory: 4Gi }
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities: { drop: ["ALL"] }
          volumeMounts:
            - { name: disc, mountPath: /var/lib/pnp/disc }
            - { name: token, mountPath: /run/secrets, readOnly: true }
            - { name: tls, mountPath: /run/tls, readOnly: true }
            - { name: tmp, mountPath: /tmp }
      volumes:
        - name: token
          secret: { secretName: pnp-token, defaultMode: 0440, items: [{ key: token, path: pnp_token }] }
        - name: tls
          secret: { secretName: pnp-tls, defaultMode: 0440 }
        - name: tmp
          emptyDir: {}
  volumeClaimTemplates:
    - metadata:
        name: disc
      spec:
        accessModes: ["ReadWriteOnce"]
        resources:
          requests: { storage: 1Gi }
