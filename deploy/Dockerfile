# One image for every bjot role; the command picks the role. From the repository root:
#   deploy/build_image.sh                                   (podman: base image from Debian, host pip config)
#   docker build -f deploy/Dockerfile -t bjot .             (docker: python:3.11-slim from a registry)
#   docker run --rm bjot router --listen tcp/0.0.0.0:7447 --insecure
#   docker run --rm -v $PWD/deploy/mission.toml:/etc/bjot/mission.toml:ro bjot \
#       robot --id 0 --config /etc/bjot/mission.toml --connect tcp/ROUTER:7447
# Any Debian-like base with python3 >= 3.11 and its venv module works (docs/deploy.md, "Building the image").
ARG BASE_IMAGE=python:3.11-slim
FROM ${BASE_IMAGE}

ENV PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    OMP_NUM_THREADS=1 \
    MKL_NUM_THREADS=1 \
    PATH=/opt/venv/bin:$PATH

# A venv: Debian's python3 has no pip of its own (and refuses system-wide installs, PEP 668);
# python:3.11-slim's pip works the same way inside it.
RUN python3 -m venv /opt/venv

# torch first and pinned, as ./dev does. With a local wheel folder holding the CPU build (build_image.sh
# mounts the host's pip configuration and wheel folders read-only), `torch==2.13.0` resolves to
# 2.13.0+cpu, which pulls no CUDA libraries. TORCH_SPEC can name another build; PIP_EXTRA_INDEX_URL an
# index (docker: `--build-arg PIP_EXTRA_INDEX_URL=https://download.pytorch.org/whl/cpu`).
ARG TORCH_SPEC="torch==2.13.0"
ARG PIP_EXTRA_INDEX_URL=""
RUN pip install ${PIP_EXTRA_INDEX_URL:+--extra-index-url "$PIP_EXTRA_INDEX_URL"} "$TORCH_SPEC"

WORKDIR /opt/bjot
COPY pyproject.toml README.md ./
COPY app ./app
COPY common ./common
COPY edge ./edge
COPY experiments ./experiments
COPY policy ./policy
COPY robot ./robot
COPY scanner ./scanner
RUN pip install ${PIP_EXTRA_INDEX_URL:+--extra-index-url "$PIP_EXTRA_INDEX_URL"} . && rm -rf /root/.cache

# Default configs (no secrets): Zenoh configs and the example mission. Certificates and
# credentials are mounted at run time at /etc/bjot/tls and /etc/bjot/secrets (docs/security.md).
COPY deploy/zenoh /etc/bjot/zenoh
COPY deploy/mission.toml /etc/bjot/mission.toml
COPY deploy/probe.py /usr/local/bin/bjot-probe

RUN useradd --uid 10001 --user-group --no-create-home --home-dir /work bjot \
    && mkdir -p /work /runs && chown bjot:bjot /work /runs && chmod 755 /usr/local/bin/bjot-probe
USER 10001:10001
WORKDIR /work

# Zenoh (TCP or TLS); a router listens here, the roles only dial out.
EXPOSE 7447
ENTRYPOINT ["bjot"]
CMD ["--help"]
