#!/usr/bin/env bash
# Run HERE (with the package registries), before a GPU machine is lent: the Python wheels the GPU machine's image
# lacks (its python3 is 3.12 with torch, numpy, scipy, pillow, msgpack, matplotlib: MuJoCo and MCAP are missing)
# into .whl/, and the EGL loader packages MuJoCo's offscreen rendering needs there into .gl/ (both git-ignored
# through .git/info/exclude; ~30 MB, inside the device tool's 64 MiB). Then, on the lent machine:
#
#   device run: command "bash scripts/gpu_study.sh", carry [".whl", ".gl"], timeout 600
#
# scripts/gpu_study.sh installs them there itself (nothing can be fetched on that machine).
set -euo pipefail
cd "$(dirname "$0")/.."
for d in /.whl/ /.gl/; do grep -qx "$d" .git/info/exclude 2>/dev/null || echo "$d" >> .git/info/exclude; done
mkdir -p .whl .gl
PLATFORMS=(--platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 --platform manylinux_2_17_x86_64
           --platform manylinux2014_x86_64 --platform manylinux1_x86_64 --platform any)
# The versions this project pins (pyproject.toml) and their own needs, minus what the image already has.
for pkg in mujoco==4.2.0 mujoco-core==4.2.0 mujoco-studio==4.2.0 glfw==2.11.1 PyOpenGL==4.0.0 mcap==1.6.0 \
           lz4==4.4.5 zstandard==0.26.0; do
    python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
        "${PLATFORMS[@]}" -d .whl "$pkg"
done
o='-oAPT::Architecture=amd64 -oAPT::Architectures=amd64 -oDir::State::Lists=/tmp/amd64'
mkdir -p /tmp/amd64/partial
apt-get $o update -qq
(cd .gl && apt-get $o download -qq libegl1 libglvnd0 libopengl0 libgl1 libglx0 libgles2)
du -sh .whl .gl
