# syntax=docker/dockerfile:1
#
# The OR cart's image: the edge agent (`bilivla edge`) and the operator console (`bilivla console`).
# No torch, no CUDA, no model server, no simulator: only protos/, services/, apps/ and edge_agent/ go in.
#
#   docker build -f deploy/edge.Dockerfile -t bilivla-edge:0.1.0 .
#   docker run --rm bilivla-edge:0.1.0 --help
#
# BASE_IMAGE is any Debian-like image whose python3 (>= 3.11) has the venv module: the default is the
# Docker Hub slim Python; scripts/build-images builds this file from a Debian root made by debootstrap
# where no registry is reachable. The same BASE_IMAGE is used by both stages (the venv is copied).
#
# CAN (socketcan): can0 is a network interface, not a /dev node, so `--device` cannot hand it to a
# container. Run with the host's network (`--network host`, as deploy/cart/compose.yaml does): the
# agent opens a CAN_RAW socket on can0, which needs no capability, so it runs as the unprivileged user
# below. Bring can0 up on the host (`ip link set can0 up type can bitrate 1000000`), never from the
# container. Only CAN adapters that are character devices (slcan on /dev/ttyACM0, PEAK's /dev/pcan*
# with python-can's pcan interface) are passed with `--device`; the user is in dialout for those.
# The camera is a device: `--device /dev/video0` (the user is in video).
#
# The default base is pinned by digest: python:3.11.13-slim-bookworm as its multi-platform index digest
# sha256:86adf8db… was published (it is the digest pinned for this tag in several public Dockerfiles).
# NOT verified against Docker Hub from here (no container registry is reachable on the machine this was
# written on): check it once with `docker buildx imagetools inspect docker.io/library/python:3.11.13-slim-bookworm`
# (the "Digest:" line) before the first build, and move tag and digest together.
ARG BASE_IMAGE=docker.io/library/python:3.11.13-slim-bookworm@sha256:86adf8dbadc3d6e82ee5dd2c74bec2e1c2467cdad47886280501df722372d2e1

FROM ${BASE_IMAGE} AS build
ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PYTHONDONTWRITEBYTECODE=1
WORKDIR /src
# The Python dependencies, locked with hashes (extras edge + console of pyproject.toml, and the build
# backend): scripts/lock-requirements writes the file, tests/test_deploy_files.py checks it against
# pyproject.toml. Nothing else is downloaded: the project itself goes in with --no-deps.
COPY deploy/requirements/edge.txt requirements.txt
RUN python3 -m venv /opt/bilivla \
    && /opt/bilivla/bin/pip install --no-cache-dir --require-hashes -r requirements.txt
COPY pyproject.toml README.md ./
COPY protos protos
COPY services services
COPY apps apps
COPY edge_agent edge_agent
RUN /opt/bilivla/bin/pip install --no-cache-dir --no-deps --no-build-isolation . \
    && /opt/bilivla/bin/pip check

FROM ${BASE_IMAGE}
ARG VERSION=0.1.0
LABEL org.opencontainers.image.title="bilivla-edge" \
      org.opencontainers.image.description="BiliVLA edge agent and operator console (no torch)" \
      org.opencontainers.image.version="${VERSION}" \
      org.opencontainers.image.licenses="Apache-2.0"
# A fixed, unprivileged uid: bind-mounted folders (recordings) and keys are chowned to it on the host.
RUN groupadd --system --gid 10001 bilivla \
    && useradd --system --uid 10001 --gid bilivla --groups video,dialout \
       --home-dir /var/lib/bilivla --shell /usr/sbin/nologin bilivla \
    && mkdir -p /var/lib/bilivla/recordings /etc/bilivla \
    && chown -R bilivla:bilivla /var/lib/bilivla
COPY --from=build /opt/bilivla /opt/bilivla
ENV PATH=/opt/bilivla/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    BILIVLA_HEALTH_URL=http://127.0.0.1:9101/metrics
# What this image promises, checked at build time: the edge imports without torch and without the
# model server or the simulator, the recorder and the console's web stack are there.
RUN python3 -c "import importlib.util as u, edge_agent.agent, edge_agent.motors, edge_agent.recorder, apps.cli, apps.console, fastapi, uvicorn; bad = [m for m in ('torch', 'transformers', 'peft', 'model_server', 'sim') if u.find_spec(m)]; assert not bad, bad" \
    && bilivla --help > /dev/null \
    && bilivla edge --help > /dev/null
# Runs as uid 10001. Its CAN heartbeat and receive threads ask for SCHED_FIFO 20 and every other thread
# for SCHED_FIFO 1 (EdgeConfig.process_realtime_priority): give the container an rtprio limit of 20
# (`--ulimit rtprio=20:20`, deploy/cart/compose.yaml); without it the agent logs the refusal and runs at
# normal priority, with the heartbeat margins of docs/deploy.md only on an idle cart computer.
USER 10001:10001
WORKDIR /var/lib/bilivla
# 9101: the edge's /metrics (EdgeConfig.metrics_port); 8090: the operator console (loopback only).
EXPOSE 9101 8090
# Healthy = the edge process has built its agent and its Prometheus exporter answers with the edge's
# metrics. Not a restart trigger: the drives quick-stop on their own when the agent's CANopen
# heartbeat stops, and a restarted agent waits idle for the operator. The console overrides this
# (deploy/cart/compose.yaml). BILIVLA_HEALTH_URL must follow metrics_port if a cart changes it.
HEALTHCHECK --interval=10s --timeout=3s --start-period=30s --retries=3 \
    CMD ["/opt/bilivla/bin/python3", "-c", "import os, sys, urllib.request as r; body = r.urlopen(os.environ['BILIVLA_HEALTH_URL'], timeout=2).read(); sys.exit(b'bilivla_edge_mode' not in body)"]
ENTRYPOINT ["bilivla"]
CMD ["edge", "--config", "/etc/bilivla/cart.toml"]
