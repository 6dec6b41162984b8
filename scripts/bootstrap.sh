#!/usr/bin/env bash
# Installs what Foresight needs on a fresh Debian machine that has Rust and
# Python 3: Debian packages (only the missing ones) and a project-local
# Python virtual environment in .venv. Safe to run again; fast when done.
set -euo pipefail
cd "$(dirname "$0")/.."

# Debian packages the build, the tests and the run need: EGL and Mesa for
# MuJoCo's offscreen rendering (llvmpipe on machines without a GPU); Vulkan
# (Mesa's lavapipe) and the X11 libraries winit loads for the window; Xvfb
# for the window's tests on machines without a screen; OpenBLAS, which the
# policy and the tokenizer open at run time for their CPU matrix products;
# libusb, which pyrealsense2 loads for RealSense cameras; openssl, with
# which the bridge's TLS test makes its certificates.
packages=(pkg-config ca-certificates python3-venv libegl1 libegl-mesa0 libgl1-mesa-dri libopengl0
  libvulkan1 mesa-vulkan-drivers libx11-6 libxcursor1 libxrandr2 libxi6 libxkbcommon-x11-0 xvfb xauth
  libopenblas0-pthread libusb-1.0-0 openssl)
missing=()
for p in "${packages[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
# python3-venv is only needed where this python3 cannot make a venv by itself.
if python3 -m venv --help >/dev/null 2>&1; then
  missing=("${missing[@]/python3-venv/}")
fi
missing=($(printf '%s\n' "${missing[@]}" | grep -v '^$' || true))
if [ ${#missing[@]} -gt 0 ]; then
  sudo=""
  [ "$(id -u)" -ne 0 ] && sudo="sudo"
  echo "bootstrap: installing Debian packages: ${missing[*]}"
  $sudo apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq "${missing[@]}"
fi

# Python packages go into .venv, never into the system.
if [ ! -x .venv/bin/python ]; then
  echo "bootstrap: creating .venv"
  python3 -m venv .venv
fi
if [ requirements.txt -nt .venv/.installed ] || [ requirements-nodeps.txt -nt .venv/.installed ]; then
  echo "bootstrap: installing Python packages into .venv"
  .venv/bin/python -m pip install -q --disable-pip-version-check -r requirements.txt
  .venv/bin/python -m pip install -q --disable-pip-version-check --no-deps -r requirements-nodeps.txt
  touch .venv/.installed
fi
