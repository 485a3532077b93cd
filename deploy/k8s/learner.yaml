# The learner: one replica (it owns the run registry), its runs on a volume claim. Actors reach
# it over gRPC (port 50052, Service `learner`); operators through the control port 50051
# (`kubectl -n pnp port-forward svc/learner 50051` then `pnp ctl --addr http://127.0.0.1:50051`).
apiVersion: v1
kind: Service
metadata:
  name: learner
  namespace: pnp
  labels:
    app.kubernetes.io/name: pnp-learner
    app.kubernetes.io/part-of: pnp
spec:
  selector:
    app.kubernetes.io/name: pnp-learner
  ports:
    - { name: control, port: 50051, targetPort: control, appProtocol: grpc }
    - { name: actors, port: 50052, targetPort: actors, appProtocol: grpc }
    - { name: metrics, port: 9101, targetPort: metrics }
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: learner
  namespace: pnp
  labels:
    app.kubernetes.io/name: pnp-learner
    app.kubernetes.io/part-of: pnp
spec:
  serviceName: learner
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: pnp-learner
  template:
    metadata:
      labels:
        app.kubernetes.io/name: pnp-learner
        app.kubernetes.io/part-of: pnp
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9101"
        prometheus.io/path: /metrics
    spec:
      securityContext:
        runAsUser: 10001
        runAsGroup: 10001
        runAsNonRoot: true
        fsGroup: 10001
        seccompProfile: { type: RuntimeDefault }
      terminationGracePeriodSeconds: 60   # time to checkpoint the running run
      containers:
        - name: learner
          image: pnp:local
          imagePullPolicy: IfNotPresent
          args:
            - learner
            - --runs=/var/lib/pnp/runs
            - --listen=0.0.0.0:50051
            - --actor-listen=0.0.0.0:50052
            - --tls-cert=/run/tls/tls.crt
            - --tls-key=/run/tls/tls.key
            - --discriminator=https://discriminator:50053
            - --discriminator-ca=/run/tls/ca.crt
            - --shm-namespace=pnp
            - --token-file=/run/secrets/pnp_token
            - --metrics-listen=0.0.0.0:9101
            - --log-format=json
          ports:
            - { name: control, containerPort: 50051 }
            - { name: actors, containerPort: 50052 }
            - { name: metrics, containerPort: 9101 }
          startupProbe:
            exec:
              # TLS on the port, which Kubernetes' own gRPC probe cannot speak: the binary's health
              # check, against the certificate's `localhost` name.
              command: ["/usr/local/bin/pnp", "ctl", "--addr=https://localhost:50051", "--tls-ca=/run/tls/ca.crt", "health"]
            periodSeconds: 5
            failureThreshold: 24          # up to 2 minutes to open the registry
          readinessProbe:
            exec:
              command: ["/usr/local/bin/pnp", "ctl", "--addr=https://localhost:50051", "--tls-ca=/run/tls/ca.crt", "health"]
            periodSeconds: 5
          livenessProbe:
            exec:
              command: ["/usr/local/bin/pnp", "ctl", "--addr=https://localhost:50051", "--tls-ca=/run/tls/ca.crt", "health"]
            periodSeconds: 10
            failureThreshold: 6
          resources:
            requests: { cpu: "2", memory: 4Gi }
            limits: { memory: 16Gi }
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities: { drop: ["ALL"] }
          volumeMounts:
            - { name: runs, mountPath: /var/lib/pnp/runs }
            - { name: token, mountPath: /run/secrets, readOnly: true }
            - { name: tls, mountPath: /run/tls, readOnly: true }
            - { name: tmp, mountPath: /tmp }        # iceoryx2's files (/tmp/iceoryx2), unused by remote actors
            - { name: shm, mountPath: /dev/shm }
      volumes:
        - name: token
          secret: { secretName: pnp-token, defaultMode: 0440, items: [{ key: token, path: pnp_token }] }
        - name: tls
          secret: { secretName: pnp-tls, defaultMode: 0440 }
        - name: tmp
          emptyDir: {}
        - name: shm
          emptyDir: { medium: Memory, sizeLimit: 1Gi }
  volumeClaimTemplates:
    - metadata:
        name: runs
      spec:
        accessModes: ["ReadWriteOnce"]
        resources:
          requests: { storage: 20Gi }
