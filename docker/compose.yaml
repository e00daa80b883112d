# The secured topology on one host: a Zenoh router (TLS, mutual TLS, user/password, access control), the server on
# the simulated robot (with its viewer, published on this host's loopback only) and a scripted operator.
# Every node is a Zenoh client of the router, with its own identity. docs/deployment.md explains each line.
#
#   1. the deployment (CA, certificates, passwords, configs), once, from the repository root:
#        .venv/bin/teleserver certs init deploy --router-host router --router-host localhost --mount-path /deploy
#      (or without a local install: docker compose -f docker/compose.yaml --profile setup run --rm certs)
#   2. GIT_COMMIT=$(git rev-parse HEAD) docker compose -f docker/compose.yaml up --build
#   3. open http://127.0.0.1:8080 (the viewer; its identity only reads)
#
# Each service mounts only its own identity's folder, read-only. Nothing here runs in CI (no container engine);
# tests/test_security_docker.py checks the commands, files and ports against the code.
name: haptic-act

services:
  certs:  # one-shot: writes ../deploy (profile "setup": not part of `up`)
    profiles: ["setup"]
    build: {context: .., dockerfile: docker/Dockerfile, target: client}
    command: ["teleserver", "certs", "init", "/deploy", "--router-host", "router", "--router-host", "localhost",
              "--mount-path", "/deploy", "--exist-ok"]
    volumes: ["../deploy:/deploy"]

  router:
    build: {context: .., dockerfile: docker/Dockerfile, target: client}
    command: ["teleserver", "router", "--config", "/deploy/router/router.json5"]
    volumes: ["../deploy/router:/deploy/router:ro"]
    ports: ["7447:7447"]  # remote operators and policy workers connect here (TLS + credentials only)
    restart: unless-stopped

  server:
    # GIT_COMMIT (from the shell, e.g. GIT_COMMIT=$(git rev-parse HEAD)): the commit its recordings name
    build: {context: .., dockerfile: docker/Dockerfile, target: server, args: {GIT_COMMIT: "${GIT_COMMIT:-}"}}
    command: ["teleserver", "serve", "--zenoh-config", "/deploy/server/server.json5",
              "--viewer-zenoh-config", "/deploy/viewer/viewer.json5", "--viewer-host", "0.0.0.0", "--viewer-expose",
              "--record-dir", "/data/recordings"]
    volumes: ["../deploy/server:/deploy/server:ro", "../deploy/viewer:/deploy/viewer:ro", "recordings:/data"]
    ports: ["127.0.0.1:8080:8080"]  # the viewer: this host's loopback only (0.0.0.0 inside the container)
    # Real-time scheduling of the control loop (SCHED_FIFO for the tick; docs/teleoperation.md, "Real time") and
    # locked memory; without them `teleserver serve` says so once and runs at normal priority.
    cap_add: [SYS_NICE, IPC_LOCK]
    ulimits: {rtprio: 99, memlock: -1}
    depends_on: [router]
    restart: on-failure  # the router may not accept connections yet at first start

  client:
    build: {context: .., dockerfile: docker/Dockerfile, target: client}
    command: ["teleclient", "--source", "scripted", "--zenoh-config", "/deploy/operator/operator.json5"]
    volumes: ["../deploy/operator:/deploy/operator:ro"]
    depends_on: [server]
    restart: on-failure

volumes:
  recordings:
