# The simulated robot (until the teleoperation server lands: the simulator demo).
# Build from the repository root:  docker build -f docker/Dockerfile -t haptic-act .
# Not built in CI (no container engine there); keep it in step with install.sh.
FROM python:3.11-slim
RUN apt-get update \
 && apt-get install -y --no-install-recommends libegl1 libegl-mesa0 libgl1-mesa-dri libgl1 libosmesa6 \
 && rm -rf /var/lib/apt/lists/*
WORKDIR /app
COPY pyproject.toml README.md ./
COPY teleserver teleserver
COPY clients clients
COPY policy policy
COPY web_assets web_assets
RUN pip install --no-cache-dir .
ENV MUJOCO_GL=egl
CMD ["teleserver", "sim-demo", "--duration", "60"]
