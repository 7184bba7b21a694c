# One image for the ray-head (replay + learner + exporter) and ray-worker (actors) services.
#   docker build -f deploy/Dockerfile -t apex-pong:latest .
# CPU-only PyTorch by default; pass --build-arg TORCH_INDEX_URL=https://download.pytorch.org/whl/cu124
# (and run with a GPU runtime) for a CUDA learner. BASE_IMAGE: another Debian-based Python 3.11
# image (e.g. a mirror's copy of the official one). Without any registry: deploy/offline/.
ARG BASE_IMAGE=python:3.11-slim-bookworm
FROM ${BASE_IMAGE}

ARG TORCH_VERSION=2.13.0
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

# procps/iproute2: `ps` and `ss` for debugging a node; tini reaps Ray's many child processes;
# wget: the health checks.
RUN apt-get update \
    && apt-get install -y --no-install-recommends procps iproute2 tini wget \
    && rm -rf /var/lib/apt/lists/*

RUN useradd --create-home --uid 1000 apex
WORKDIR /app

# Dependencies first so that code edits do not reinstall torch and ray.
COPY pyproject.toml README.md ./
RUN pip install "torch==${TORCH_VERSION}" --index-url "${TORCH_INDEX_URL}"
COPY apex_pong ./apex_pong
RUN pip install .

COPY deploy/entrypoints ./deploy/entrypoints
RUN chmod +x deploy/entrypoints/*.sh \
    && mkdir -p /app/runs /tmp/ray \
    && chown -R apex:apex /app/runs /tmp/ray

USER apex
ENTRYPOINT ["/usr/bin/tini", "--"]
CMD ["/app/deploy/entrypoints/ray-head.sh"]
