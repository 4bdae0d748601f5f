# One image for every bjot role; the command picks the role:
#   docker build -f deploy/Dockerfile -t bjot .          (from the repository root)
#   docker run --rm bjot router --listen tcp/0.0.0.0:7447
#   docker run --rm -v $PWD/deploy/mission.toml:/etc/bjot/mission.toml:ro bjot \
#       robot --id 0 --config /etc/bjot/mission.toml --connect tcp/ROUTER:7447
FROM python:3.11-slim

ENV PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    OMP_NUM_THREADS=1 \
    MKL_NUM_THREADS=1

# torch first and pinned, as ./dev does. TORCH_SPEC can name another build, e.g. a CPU-only wheel
# from a local index (`--build-arg PIP_EXTRA_INDEX_URL=...`), to keep the image small.
ARG TORCH_SPEC="torch==2.13.0"
ARG PIP_EXTRA_INDEX_URL=""
RUN pip install ${PIP_EXTRA_INDEX_URL:+--extra-index-url "$PIP_EXTRA_INDEX_URL"} "$TORCH_SPEC"

WORKDIR /opt/bjot
COPY pyproject.toml README.md ./
COPY app ./app
COPY common ./common
COPY edge ./edge
COPY experiments ./experiments
COPY robot ./robot
COPY scanner ./scanner
RUN pip install . && rm -rf /root/.cache

# Default configs (no secrets): Zenoh configs and the example mission. Certificates and
# credentials are mounted at run time at /etc/bjot/tls and /etc/bjot/secrets (docs/security.md).
COPY deploy/zenoh /etc/bjot/zenoh
COPY deploy/mission.toml /etc/bjot/mission.toml
COPY deploy/probe.py /usr/local/bin/bjot-probe

RUN useradd --uid 10001 --user-group --no-create-home --home-dir /work bjot \
    && mkdir -p /work && chown bjot:bjot /work && chmod 755 /usr/local/bin/bjot-probe
USER 10001:10001
WORKDIR /work

# Zenoh (TCP or TLS); a router listens here, the roles only dial out.
EXPOSE 7447
ENTRYPOINT ["bjot"]
CMD ["--help"]
