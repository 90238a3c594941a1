# The OR cart: its Zenoh router, the edge agent and the operator console (docs/deploy.md).
#
#   cd deploy/cart && docker compose up -d          (settings in deploy/cart/.env, see docs/deploy.md)
#
# Everything runs in the host's network namespace: the edge agent needs can0 (socketcan is a network
# interface, not a device node), the console is served on the cart's own loopback (it has no login),
# and the router is the cart's only door to the GPU box (mTLS on tls/0.0.0.0:7447). Host paths are
# relative to this file; every one is in the repository or made by a command in docs/deploy.md.
# Project name: `docker compose -p bilivla-cart …` (the top-level `name:` key is newer than the schema the tests use).

x-edge-image: &edge-image ${BILIVLA_EDGE_IMAGE:-bilivla-edge:0.1.0}

services:
  zenoh-router:
    image: ${ZENOH_IMAGE:-docker.io/eclipse/zenoh:1.10.2}
    init: true
    restart: unless-stopped
    network_mode: host
    command: ["-c", "/etc/zenoh/zenohd.json5"]
    environment:
      RUST_LOG: ${ZENOH_LOG:-info}
    # The cart router dials tls/gpu-router:7447; the name must match the GPU router's certificate.
    extra_hosts:
      - "gpu-router:${BILIVLA_GPU_BOX_ADDRESS:?set BILIVLA_GPU_BOX_ADDRESS (deploy/cart/.env) to the GPU box's address}"
    volumes:
      - ../zenoh/cart-router.json5:/etc/zenoh/zenohd.json5:ro
      # Made by `bilivla certs init deploy/certs`; on the cart only ca.pem and this cart's certificates.
      - ${BILIVLA_CERTS_DIR:-../certs}:/etc/zenoh/certs:ro
    healthcheck:
      test: ["CMD", "nc", "-z", "127.0.0.1", "7447"]
      interval: 10s
      timeout: 3s
      retries: 3
      start_period: 10s

  edge:
    image: *edge-image
    build:
      context: ../..
      dockerfile: deploy/edge.Dockerfile
      args:
        BASE_IMAGE: ${BILIVLA_EDGE_BASE_IMAGE:-docker.io/library/python:3.11.13-slim-bookworm@sha256:86adf8dbadc3d6e82ee5dd2c74bec2e1c2467cdad47886280501df722372d2e1}
    init: true
    # A restarted agent comes back idle and moves only after the operator enables it again; while it is
    # down the drives have quick-stopped on the loss of its CANopen heartbeat.
    restart: unless-stopped
    # SIGTERM closes the agent cleanly (drives disabled, recording finished) well within this.
    stop_grace_period: 15s
    # Real-time scheduling for the agent (uid 10001): SCHED_FIFO 20 for its CAN heartbeat and receive
    # threads, 1 for every other thread (docs/deploy.md, "The drives' heartbeat"). An rtprio limit lets a
    # non-root user do it without CAP_SYS_NICE (which a non-root process does not hold even when added).
    # Refused, the agent logs it and runs at normal priority.
    ulimits:
      rtprio:
        soft: 20
        hard: 20
    network_mode: host
    depends_on:
      zenoh-router:
        condition: service_healthy
    devices:
      - ${BILIVLA_CAMERA_DEVICE:-/dev/video0}:/dev/video0
    # The host's gid of /dev/video0 (44 on Debian and Ubuntu).
    group_add:
      - "${BILIVLA_VIDEO_GID:-44}"
    command:
      - edge
      - --config
      - /etc/bilivla/cart.toml
      - --cart-id
      - ${BILIVLA_CART_ID:-cart-1}
      - --connect
      - tls/127.0.0.1:7447
      - --set
      - zenoh.tls.root_ca_certificate=/etc/bilivla/certs/ca.pem
      - --set
      - zenoh.tls.certificate=/etc/bilivla/certs/edge-${BILIVLA_CART_ID:-cart-1}.pem
      - --set
      - zenoh.tls.private_key=/etc/bilivla/certs/edge-${BILIVLA_CART_ID:-cart-1}-key.pem
      - --set
      - recorder.directory=/var/lib/bilivla/recordings
      # The model servers' decision keys (bilivla certs init): only their signed decisions move the cart.
      - --set
      - trust.server_keys_file=/etc/bilivla/certs/server-keys.toml
    environment:
      # Read by the image's health check only: follow metrics_port of the cart's config.
      BILIVLA_HEALTH_URL: http://127.0.0.1:${BILIVLA_METRICS_PORT:-9101}/metrics
    volumes:
      - ${BILIVLA_CART_CONFIG:-../cart.example.toml}:/etc/bilivla/cart.toml:ro
      - ${BILIVLA_CERTS_DIR:-../certs}:/etc/bilivla/certs:ro
      # The flight recordings (MCAP): the cart's data disk, owned by uid 10001.
      - ${BILIVLA_RECORDINGS_DIR:-/var/lib/bilivla/recordings}:/var/lib/bilivla/recordings

  console:
    image: *edge-image
    init: true
    # Losing the console moves nothing (it never sends on its own), so restarting it is always safe.
    restart: unless-stopped
    network_mode: host
    depends_on:
      zenoh-router:
        condition: service_healthy
    command:
      - console
      - --cart-config
      - /etc/bilivla/cart.toml
      - --cart-id
      - ${BILIVLA_CART_ID:-cart-1}
      - --connect
      - tls/127.0.0.1:7447
      # Loopback only: the console has no login; open it in the cart's own browser.
      - --host
      - 127.0.0.1
      - --port
      - "${BILIVLA_CONSOLE_PORT:-8090}"
    environment:
      # The console joins the mTLS router as operator-console (services.zenoh_session.operator_config).
      BILIVLA_TLS_DIR: /etc/bilivla/certs
      BILIVLA_TLS_IDENTITY: operator-console
    volumes:
      - ${BILIVLA_CART_CONFIG:-../cart.example.toml}:/etc/bilivla/cart.toml:ro
      - ${BILIVLA_CERTS_DIR:-../certs}:/etc/bilivla/certs:ro
    healthcheck:
      test:
        - CMD
        - /opt/bilivla/bin/python3
        - -c
        - "import urllib.request as r; r.urlopen('http://127.0.0.1:${BILIVLA_CONSOLE_PORT:-8090}/api/status', timeout=2)"
      interval: 10s
      timeout: 3s
      retries: 3
      start_period: 20s
