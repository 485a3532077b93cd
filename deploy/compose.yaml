# The pnp cluster on one host: a learner, a discriminator and N actors (docs/deploy.md).
#
#   bash deploy/build-image.sh                       # the image pnp:local, from local files
#   docker compose -f deploy/compose.yaml up -d      # or docker-compose (1.29) where that is what there is
#   PNP_ACTORS=4 docker compose -f deploy/compose.yaml up -d   # or: up -d --scale actor=4
#   target/release/pnp ctl --addr http://127.0.0.1:50051 --token-file deploy/token.example list
#
# Settings (environment or deploy/.env): PNP_IMAGE (pnp:local), PNP_ACTORS (1), PNP_TOKEN_FILE
# (./token.example, relative to this file; must be readable by uid 10001), PNP_CONTROL_PORT
# (50051, published on 127.0.0.1 only), PNP_LEARNER_START (--start=small: the run the learner
# starts at boot unless its registry has one; --start=PRESET or a path inside the container;
# set it empty to start nothing), PNP_LOG (info).
#
# Actors and the learner share iceoryx2's state across containers (why and how it was tested:
# docs/deploy.md, "iceoryx2 between containers"):
#   - /dev/shm: one tmpfs volume (shm, 1 GB) on the learner and every actor: iceoryx2's data
#     segments, connections and dynamic configs are POSIX shared memory (shm_open: /dev/shm);
#   - /tmp/iceoryx2: one tmpfs volume (iceoryx2) on the same containers: its service and node
#     files, the node-monitor file locks and the unix datagram sockets of its events;
#   - one uid (10001, the image's user): iceoryx2 creates its files owner-only.
# Volumes rather than `ipc: shareable` + `ipc: "service:learner"`: a joined IPC namespace shares
# the learner's /dev/shm only until the learner container restarts (it gets a fresh one, the
# actors keep the old one); the volumes outlive any one container. iceoryx2 needs no SysV IPC
# (no shared IPC namespace) and no shared PID namespace: its liveness checks are fcntl locks and
# its ids carry the creation time besides the pid.

x-pnp: &pnp
  image: ${PNP_IMAGE:-pnp:local}
  init: true                     # signals reach pnp (tini as PID 1), zombies are reaped
  user: "10001:10001"
  environment:
    RUST_LOG: ${PNP_LOG:-info}
  secrets:
    - pnp_token
  logging:
    driver: json-file
    options: { max-size: "20m", max-file: "3" }

services:
  discriminator:
    <<: *pnp
    command:
      - discriminator
      - --state=/var/lib/pnp/disc
      - --listen=0.0.0.0:50053
      - --token-file=/run/secrets/pnp_token
      - --metrics-listen=0.0.0.0:9102
      - --log-format=json
    volumes:
      - disc:/var/lib/pnp/disc
    restart: unless-stopped
    healthcheck:
      test: ["CMD", "/usr/local/bin/pnp", "ctl", "--addr", "http://127.0.0.1:50053", "--token-file", "/run/secrets/pnp_token", "health"]
      interval: 5s
      timeout: 3s
      retries: 5
      start_period: 20s

  learner:
    <<: *pnp
    # one string (split like a shell line) so that PNP_LEARNER_START can be empty: no run at boot
    command: >-
      learner
      --runs=/var/lib/pnp/runs
      --listen=0.0.0.0:50051
      --actor-listen=0.0.0.0:50052
      --discriminator=http://discriminator:50053
      --shm-namespace=pnp
      --token-file=/run/secrets/pnp_token
      --metrics-listen=0.0.0.0:9101
      --log-format=json
      ${PNP_LEARNER_START---start=small}
    volumes:
      - runs:/var/lib/pnp/runs
      - &shm { type: volume, source: shm, target: /dev/shm, volume: { nocopy: true } }
      - &iceoryx2 { type: volume, source: iceoryx2, target: /tmp/iceoryx2, volume: { nocopy: true } }
    ports:
      - "127.0.0.1:${PNP_CONTROL_PORT:-50051}:50051"   # control (pnp ctl), host loopback only
      - "127.0.0.1::9101"                              # metrics: `docker compose port learner 9101`
    depends_on:
      discriminator:
        condition: service_healthy
    restart: unless-stopped
    stop_grace_period: 30s       # time to checkpoint the running run
    healthcheck:
      test: ["CMD", "/usr/local/bin/pnp", "ctl", "--addr", "http://127.0.0.1:50051", "--token-file", "/run/secrets/pnp_token", "health"]
      interval: 5s
      timeout: 3s
      retries: 5
      start_period: 30s

  actor:
    <<: *pnp
    # --name defaults to the hostname: each replica's container id
    command:
      - actor
      - --learner=http://learner:50052
      - --transport=auto
      - --token-file=/run/secrets/pnp_token
      - --metrics-listen=0.0.0.0:9103
      - --log-format=json
    volumes:
      - *shm
      - *iceoryx2
    depends_on:
      learner:
        condition: service_healthy
    restart: unless-stopped
    deploy:
      replicas: ${PNP_ACTORS:-1}
    healthcheck:
      test: ["CMD", "/usr/local/bin/busybox", "wget", "-q", "-O", "/dev/null", "http://127.0.0.1:9103/healthz"]
      interval: 10s
      timeout: 3s
      retries: 3
      start_period: 30s

secrets:
  pnp_token:
    file: ${PNP_TOKEN_FILE:-./token.example}

volumes:
  runs: {}                       # the run registry and artifacts (/var/lib/pnp/runs)
  disc: {}                       # the discriminator's reward nets (/var/lib/pnp/disc)
  # iceoryx2's state, both tmpfs (mounted once by the local driver, shared by the containers,
  # emptied when the last of them stops): shared memory, and iceoryx2's files. Mounted with
  # `nocopy`, so that their owner and mode are these options, not those of an image directory.
  shm:
    driver: local
    driver_opts:
      type: tmpfs
      device: tmpfs
      o: "size=1g,uid=10001,gid=10001,mode=1777"
  iceoryx2:
    driver: local
    driver_opts:
      type: tmpfs
      device: tmpfs
      o: "size=64m,uid=10001,gid=10001,mode=0700"
