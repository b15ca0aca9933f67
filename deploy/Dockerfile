# syntax=docker/dockerfile:1
# One image for every auv-stack service; compose picks the command (python -m services.<x>).
# Build from the repository root:  docker build -f deploy/Dockerfile -t auv-stack .
# Multi-arch (the robot is 64-bit ARM):  docker buildx build --platform linux/arm64,linux/amd64 ...

ARG PYTHON_IMAGE=python:3.11-slim

# ---- build: turn the source tree into a wheel (no dev extra, no tests in the image) ----
FROM ${PYTHON_IMAGE} AS build
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
WORKDIR /src
# .dockerignore keeps .venv, .git, tests, bench and firmware builds out of the context.
COPY . /src
RUN python -m pip wheel --no-deps --wheel-dir /wheels /src

# ---- runtime ----
FROM ${PYTHON_IMAGE}
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PYTHONUNBUFFERED=1 PYTHONDONTWRITEBYTECODE=1 \
    VIRTUAL_ENV=/opt/auv-stack/venv \
    PATH=/opt/auv-stack/venv/bin:$PATH

# Runtime dependencies come from PyPI as wheels (eclipse-zenoh, numpy, pydantic-core ship
# manylinux wheels for amd64 and aarch64), so no compiler is needed in the image.
COPY --from=build /wheels /wheels
RUN python -m venv "$VIRTUAL_ENV" \
 && "$VIRTUAL_ENV/bin/pip" install /wheels/*.whl \
 && rm -rf /wheels

# Non-root user; dialout (gid 20 on Debian, as on the robot) opens /dev/ttyUSB*/ttyACM*.
RUN groupadd --system auv \
 && useradd --system --gid auv --groups dialout --home-dir /var/lib/auv --shell /usr/sbin/nologin auv \
 && mkdir -p /etc/auv /var/lib/auv \
 && chown auv:auv /var/lib/auv
# No configuration is baked in: compose mounts ../config at /etc/auv read-only and sets
# AUV_CONFIG; without it a service runs on the SPEC defaults.

USER auv
WORKDIR /var/lib/auv
# Ports: 7447 Zenoh router, 5760 simulated robot (wire protocol over TCP),
# 8000 dashboard HTTP API, 8080 viser 3D view.
EXPOSE 7447 5760 8000 8080
STOPSIGNAL SIGTERM
CMD ["python", "-m", "services.router"]
