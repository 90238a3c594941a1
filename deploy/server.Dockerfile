# syntax=docker/dockerfile:1
#
# The GPU box's image: the model server (`bilivla serve`) with torch, transformers and peft, and the
# model-version tools (`bilivla model …`). Only protos/, services/, apps/ and model_server/ go in.
#
#   docker build -f deploy/server.Dockerfile -t bilivla-server:0.1.0 .
#   docker run --rm --gpus all -v /srv/bilivla/models:/models:ro bilivla-server:0.1.0 serve --help
#
# BASE_IMAGE: a CUDA runtime image whose CUDA the torch build of TORCH_INDEX_URL supports (torch's
# wheels bring their own CUDA libraries; the base supplies the OS and the driver hook-up of the NVIDIA
# container toolkit). Any Debian or Ubuntu image with apt builds it too (no GPU then).
# Models are never baked in: the registry is mounted read-only at /models from the host.
#
# The default base is pinned by digest: nvidia/cuda:12.8.1-runtime-ubuntu24.04 as sha256:ebef3c17… (the
# digest pinned for this tag in many public Dockerfiles, llama.cpp's among them).
# NOT verified against Docker Hub from here (no container registry is reachable on the machine this was
# written on): check it once with `docker buildx imagetools inspect docker.io/nvidia/cuda:12.8.1-runtime-ubuntu24.04`
# (the "Digest:" line) before the first build, and move tag and digest together.
ARG BASE_IMAGE=docker.io/nvidia/cuda:12.8.1-runtime-ubuntu24.04@sha256:ebef3c171eeef0298e4eb2e4be843105edf3b8b0ac45e0b43acee358e8046867

FROM ${BASE_IMAGE} AS build
ARG TORCH_VERSION=2.13.0
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cu128
ENV DEBIAN_FRONTEND=noninteractive \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PYTHONDONTWRITEBYTECODE=1
# Versions come with the base image's release; pinning Debian/Ubuntu package versions breaks every
# base update without making the build more reproducible than the base tag already is.
# hadolint ignore=DL3008
RUN apt-get update \
    && apt-get install -y --no-install-recommends python3 python3-venv ca-certificates \
    && rm -rf /var/lib/apt/lists/*
WORKDIR /src
# torch first, from the CUDA index (the version pyproject.toml pins). It and the CUDA libraries it brings
# are pinned by version and index, not by hash: their hashes are those of TORCH_INDEX_URL's wheels,
# which scripts/lock-requirements cannot read (it locks from PyPI). Then everything else, locked with
# hashes (extra vla without torch, and the build backend; checked against pyproject.toml by
# tests/test_deploy_files.py), and the project itself with --no-deps; pip check confirms the torch
# installed first satisfies what the locked packages require of it.
COPY deploy/requirements/server.txt requirements.txt
RUN python3 -m venv /opt/bilivla \
    && /opt/bilivla/bin/pip install --no-cache-dir --index-url "${TORCH_INDEX_URL}" "torch==${TORCH_VERSION}" \
    && /opt/bilivla/bin/pip install --no-cache-dir --require-hashes --no-deps -r requirements.txt
COPY pyproject.toml README.md ./
COPY protos protos
COPY services services
COPY apps apps
COPY model_server model_server
RUN /opt/bilivla/bin/pip install --no-cache-dir --no-deps --no-build-isolation . \
    && /opt/bilivla/bin/pip check

FROM ${BASE_IMAGE}
ARG VERSION=0.1.0
LABEL org.opencontainers.image.title="bilivla-server" \
      org.opencontainers.image.description="BiliVLA model server (torch, transformers, peft)" \
      org.opencontainers.image.version="${VERSION}" \
      org.opencontainers.image.licenses="Apache-2.0"
ENV DEBIAN_FRONTEND=noninteractive
# hadolint ignore=DL3008
RUN apt-get update \
    && apt-get install -y --no-install-recommends python3 ca-certificates \
    && rm -rf /var/lib/apt/lists/* \
    && groupadd --system --gid 10001 bilivla \
    && useradd --system --uid 10001 --gid bilivla --home-dir /var/lib/bilivla --shell /usr/sbin/nologin bilivla \
    && mkdir -p /var/lib/bilivla/hf /etc/bilivla /models \
    && chown -R bilivla:bilivla /var/lib/bilivla
COPY --from=build /opt/bilivla /opt/bilivla
# Offline: checkpoints come from the mounted registry only, never from a hub.
ENV PATH=/opt/bilivla/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    HF_HOME=/var/lib/bilivla/hf \
    HF_HUB_OFFLINE=1 \
    TRANSFORMERS_OFFLINE=1 \
    BILIVLA_HTTP_PORT=9102
# What this image promises, checked at build time: the VLA stack imports, the edge agent is not here.
RUN python3 -c "import importlib.util as u, torch, transformers, peft, model_server.server, model_server.backends.qwen_vl, apps.cli; bad = [m for m in ('edge_agent', 'sim') if u.find_spec(m)]; assert not bad, bad" \
    && bilivla --help > /dev/null \
    && bilivla serve --help > /dev/null
USER 10001:10001
WORKDIR /var/lib/bilivla
# 9102: HTTP API, /ready, /metrics (ServerConfig.http_port).
EXPOSE 9102
# Healthy = /ready answers 200: the model is loaded, warmed up and its Zenoh queryable declared
# (503 "loading" before). Loading an 8B checkpoint takes minutes, hence the start period.
# BILIVLA_HTTP_PORT is read by this check only (the server takes its port from its config or
# --http-port): keep the two equal, as deploy/gpu/compose.yaml does for each server.
HEALTHCHECK --interval=10s --timeout=3s --start-period=600s --retries=3 \
    CMD ["/opt/bilivla/bin/python3", "-c", "import os, urllib.request as r; r.urlopen('http://127.0.0.1:%s/ready' % os.environ['BILIVLA_HTTP_PORT'], timeout=2)"]
ENTRYPOINT ["bilivla"]
CMD ["serve", "--config", "/etc/bilivla/server.toml"]
