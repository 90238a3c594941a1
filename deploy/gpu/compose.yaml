# The GPU box: its Zenoh router, the model servers of the pool, Prometheus and Grafana (docs/deploy.md).
#
#   cd deploy/gpu && docker compose up -d                            (one model server)
#   cd deploy/gpu && docker compose --profile second-server up -d    (two servers in the same pool)
#
# Everything runs in the host's network namespace: the router listens on tls/0.0.0.0:7447 for the
# carts, the servers reach it on loopback, Prometheus scrapes the servers on loopback and the carts
# over the network, and Grafana reads Prometheus at localhost:9090. Only 7447 (Zenoh, mTLS) and 3000
# (Grafana) need to be reachable from outside. Host paths are relative to this file; every one is in
# the repository or made by a command in docs/deploy.md.
# Project name: `docker compose -p bilivla-gpu …` (the top-level `name:` key is newer than the schema the tests use).

# One model server of the pool. Each server has its own id (its Zenoh liveliness token, admin key
# space and certificate server-<id>.pem), its own HTTP port and its own GPU; it answers on
# bilivla/infer/<pool>/<id> and the carts share themselves out over the pool's live servers (edge_agent/pool.py),
# so adding a server is adding one line below.
x-model-server: &model-server
  image: ${BILIVLA_SERVER_IMAGE:-bilivla-server:0.1.0}
  build:
    context: ../..
    dockerfile: deploy/server.Dockerfile
  init: true
  restart: unless-stopped
  stop_grace_period: 30s
  network_mode: host
  depends_on:
    gpu-router:
      condition: service_healthy
  # A shell only to put the server's id and port into its arguments; exec hands the process over.
  entrypoint: ["/bin/sh", "-c"]
  command:
    - >-
      exec bilivla serve --config /etc/bilivla/server.toml
      --server-id "$$BILIVLA_SERVER_ID" --http-port "$$BILIVLA_HTTP_PORT"
      --connect tls/127.0.0.1:7447 --registry /models
      --set http_host=127.0.0.1
      --set zenoh.tls.root_ca_certificate=/etc/bilivla/certs/ca.pem
      --set "zenoh.tls.certificate=/etc/bilivla/certs/server-$$BILIVLA_SERVER_ID.pem"
      --set "zenoh.tls.private_key=/etc/bilivla/certs/server-$$BILIVLA_SERVER_ID-key.pem"
      --set "signing_key=/etc/bilivla/certs/server-$$BILIVLA_SERVER_ID-decision-key.pem"
  environment: &server-env
    BILIVLA_SERVER_ID: gpu-1
    # Also what the image's health check asks for /ready.
    BILIVLA_HTTP_PORT: "9102"
    BILIVLA_ADMIN_TOKEN: ${BILIVLA_ADMIN_TOKEN:?set BILIVLA_ADMIN_TOKEN (deploy/gpu/.env) for the HTTP admin API}
  volumes:
    - ${BILIVLA_SERVER_CONFIG:-../server.example.toml}:/etc/bilivla/server.toml:ro
    # The model registry (`bilivla model pack`), read-only: a server never changes a version's files.
    - ${BILIVLA_MODELS_DIR:-/srv/bilivla/models}:/models:ro
    # Made by `bilivla certs init deploy/certs`; on the GPU box only ca.pem and its own certificates.
    - ${BILIVLA_CERTS_DIR:-../certs}:/etc/bilivla/certs:ro
  # Its own GPU and only that one (the host's index or UUID, `nvidia-smi -L`): inside the container it is
  # the only device, so nothing sets CUDA_VISIBLE_DEVICES. The second server reserves another (x-gpu-2).
  deploy:
    resources:
      reservations:
        devices:
          - driver: nvidia
            device_ids: ["${BILIVLA_GPU_1:-0}"]
            capabilities: [gpu]

x-gpu-2: &gpu-2
  resources:
    reservations:
      devices:
        - driver: nvidia
          device_ids: ["${BILIVLA_GPU_2:-1}"]
          capabilities: [gpu]

services:
  gpu-router:
    image: ${ZENOH_IMAGE:-docker.io/eclipse/zenoh:1.10.2}
    init: true
    restart: unless-stopped
    network_mode: host
    command: ["-c", "/etc/zenoh/zenohd.json5"]
    environment:
      RUST_LOG: ${ZENOH_LOG:-info}
    volumes:
      - ../zenoh/gpu-router.json5:/etc/zenoh/zenohd.json5:ro
      - ${BILIVLA_CERTS_DIR:-../certs}:/etc/zenoh/certs:ro
    healthcheck:
      test: ["CMD", "nc", "-z", "127.0.0.1", "7447"]
      interval: 10s
      timeout: 3s
      retries: 3
      start_period: 10s

  model-server-1: *model-server
  model-server-2: {<<: *model-server, profiles: [second-server], deploy: *gpu-2, environment: {<<: *server-env, BILIVLA_SERVER_ID: gpu-2, BILIVLA_HTTP_PORT: "9112"}}

  prometheus:
    image: ${PROMETHEUS_IMAGE:-docker.io/prom/prometheus:v3.5.0}
    restart: unless-stopped
    network_mode: host
    command:
      - --config.file=/etc/prometheus/prometheus.yml
      - --storage.tsdb.path=/prometheus
      - --storage.tsdb.retention.time=${PROMETHEUS_RETENTION:-30d}
      # Loopback only: Grafana is the way in.
      - --web.listen-address=127.0.0.1:9090
    # The target names of deploy/prometheus/prometheus.yml: servers on this host, carts on the network.
    extra_hosts:
      - "gpu-1:127.0.0.1"
      - "gpu-2:127.0.0.1"
      - "or-cart-1:${BILIVLA_CART_ADDRESS:?set BILIVLA_CART_ADDRESS (deploy/gpu/.env) to the cart's address}"
    volumes:
      # prometheus.yml and the rules.yml it names (relative to itself).
      - ../prometheus:/etc/prometheus:ro
      - prometheus-data:/prometheus
    healthcheck:
      test: ["CMD", "wget", "-q", "--spider", "http://127.0.0.1:9090/-/ready"]
      interval: 15s
      timeout: 3s
      retries: 3
      start_period: 30s

  grafana:
    image: ${GRAFANA_IMAGE:-docker.io/grafana/grafana:12.3.0}
    restart: unless-stopped
    network_mode: host
    depends_on:
      prometheus:
        condition: service_healthy
    environment:
      GF_SECURITY_ADMIN_PASSWORD: ${GRAFANA_ADMIN_PASSWORD:?set GRAFANA_ADMIN_PASSWORD (deploy/gpu/.env)}
      GF_USERS_ALLOW_SIGN_UP: "false"
      # No internet from the GPU box: no update checks, no usage reports.
      GF_ANALYTICS_REPORTING_ENABLED: "false"
      GF_ANALYTICS_CHECK_FOR_UPDATES: "false"
      GF_ANALYTICS_CHECK_FOR_PLUGIN_UPDATES: "false"
    volumes:
      - ../grafana/provisioning:/etc/grafana/provisioning:ro
      - ../grafana/dashboards:/var/lib/grafana/dashboards/bilivla:ro
      - grafana-data:/var/lib/grafana
    healthcheck:
      test: ["CMD", "wget", "-q", "--spider", "http://127.0.0.1:3000/api/health"]
      interval: 15s
      timeout: 3s
      retries: 3
      start_period: 30s

volumes:
  prometheus-data:
  grafana-data:
