# syntax=docker/dockerfile:1
#
# dualcan: the dual adaptive controller firmware, the plant emulator and the HIL tools
# in one image. Build from the repository root (compose does this for you):
#
#   docker build -f docker/Dockerfile -t dualcan .
#   docker run --rm dualcan --help
#
# The entry point is the `dualcan` CLI, so `docker run dualcan run --seconds 10` runs a
# dry run. Outputs go to /data (a volume). Nodes started with
# `--status-file /run/dualcan/status.json` are checked by the HEALTHCHECK below.

# The base: the official Python image. Where the registry cannot be reached, a local
# stand-in with the same Python minor version is built by docker/build-standin.sh.
ARG BASE_IMAGE=python:3.11-slim-bookworm
FROM ${BASE_IMAGE}

LABEL org.opencontainers.image.title="dualcan" \
      org.opencontainers.image.description="Dual adaptive control of a differential-drive robot (Bugeja & Fabri) as CAN firmware, with a plant emulator and HIL tools" \
      org.opencontainers.image.licenses="MIT" \
      org.opencontainers.image.version="0.1.0"

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PIP_NO_CACHE_DIR=1 \
    MPLBACKEND=Agg \
    MPLCONFIGDIR=/tmp/matplotlib

# A fixed, unprivileged user; /run/dualcan (status files), /data (outputs) and
# /run/dualcan-token (the bus token, 0700) are its own. A named volume mounted on one
# of them starts as a copy of this directory, owner and mode included.
RUN groupadd --system --gid 10001 dualcan \
 && useradd --system --uid 10001 --gid dualcan --home-dir /home/dualcan --create-home \
        --shell /usr/sbin/nologin dualcan \
 && install -d -o dualcan -g dualcan -m 0755 /run/dualcan /data \
 && install -d -o dualcan -g dualcan -m 0700 /run/dualcan-token

# Only what the package needs (see .dockerignore), the metadata first.
WORKDIR /opt/dualcan/src
COPY pyproject.toml README.md ./
COPY protocol/ protocol/
COPY firmware/ firmware/
COPY plant_emulator/ plant_emulator/
COPY hil/ hil/
COPY docs/ docs/
RUN pip install --no-cache-dir . \
 && python -c "import firmware, plant_emulator, protocol, hil.health" \
 && dualcan --help > /dev/null

USER 10001:10001
WORKDIR /data
VOLUME ["/data"]

# 0 healthy, 1 unhealthy: the node's status file is fresh and reports no fault.
HEALTHCHECK --interval=5s --timeout=3s --start-period=20s --retries=3 \
    CMD ["python", "-m", "hil.health", "/run/dualcan/status.json", "--max-age", "5"]

ENTRYPOINT ["dualcan"]
CMD ["--help"]
