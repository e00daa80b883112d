# Images of the teleoperation system; see docs/deployment.md and docker/compose.yaml.
#   docker build -f docker/Dockerfile --target server -t haptic-act-server .    # teleserver (MuJoCo + Mesa)
#   docker build -f docker/Dockerfile --target client -t haptic-act-client .    # teleclient, router, certs
# Add --build-arg GIT_COMMIT=$(git rev-parse HEAD) so that the recordings name the code (the image has no .git).
# Build from the repository root. Not built in CI (no container engine there); keep it in step with install.sh.
# Certificates and keys are never baked in: docker/compose.yaml mounts each identity's folder read-only.
FROM python:3.11-slim AS base
ARG GIT_COMMIT=""
ENV PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1 TELESERVER_GIT_COMMIT=${GIT_COMMIT}
WORKDIR /app
COPY pyproject.toml README.md ./
COPY teleproto teleproto
COPY teleserver teleserver
COPY scenarios scenarios
COPY clients clients
COPY policy policy
COPY web_assets web_assets
RUN pip install . && useradd --create-home --uid 1000 tele && mkdir /data && chown tele /data
USER tele

# The client shim (and `teleserver router`, `teleserver certs`): no rendering libraries needed.
FROM base AS client
CMD ["teleclient", "--source", "scripted"]

# The server on the simulated robot: Mesa for offscreen camera rendering without a GPU (EGL).
FROM base AS server
USER root
RUN apt-get update \
 && apt-get install -y --no-install-recommends libegl1 libegl-mesa0 libgl1-mesa-dri libgl1 libosmesa6 \
 && rm -rf /var/lib/apt/lists/*
USER tele
ENV MUJOCO_GL=egl
EXPOSE 8080
CMD ["teleserver", "serve"]
