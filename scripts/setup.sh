#!/usr/bin/env bash
# One-command set-up for sbp-rl on a bare Debian or Ubuntu machine (with or without a GPU).
#
#   bash scripts/setup.sh
#
# 1. makes sure SAPIEN can render: a GPU's Vulkan driver, or Mesa's lavapipe >= 24.3 (CPU rendering);
# 2. creates .venv, installs torch (CPU build when no NVIDIA GPU is present), then sbp-rl[dev];
# 3. renders one RGB-D frame of a ManiSkill task to prove the whole stack works.
#
# Safe to run again: each step checks what is already there.
# Environment: PYTHON (interpreter for the venv, default python3), TORCH_SPEC (default torch==2.13.0),
# TORCH_INDEX_URL (an extra pip index for torch, e.g. https://download.pytorch.org/whl/cpu),
# SBP_SKIP_SYSTEM=1 (skip the system-package step).
set -euo pipefail

cd "$(dirname "${BASH_SOURCE[0]}")/.."
MIN_MESA="24.3"
PYTHON="${PYTHON:-python3}"
TORCH_SPEC="${TORCH_SPEC:-torch==2.13.0}"

say() { printf '\033[1m[setup]\033[0m %s\n' "$*"; }
die() { printf '\033[1;31m[setup] error:\033[0m %s\n' "$*" >&2; exit 1; }

version_ge() { [ "$(printf '%s\n%s\n' "$2" "$1" | sort -V | head -n1)" = "$2" ]; }

as_root() {
    if [ "$(id -u)" -eq 0 ]; then "$@"
    elif command -v sudo >/dev/null 2>&1; then sudo "$@"
    else die "installing system packages needs root; run as root or install sudo (or set SBP_SKIP_SYSTEM=1 and install a Vulkan driver yourself)"
    fi
}

have_nvidia_gpu() { command -v nvidia-smi >/dev/null 2>&1 && nvidia-smi -L >/dev/null 2>&1; }

installed_mesa_vulkan() { dpkg-query -W -f='${Version}' mesa-vulkan-drivers 2>/dev/null | sed -E 's/^[0-9]+://; s/[-+~].*$//' || true; }

# ---------------------------------------------------------------- 1. Vulkan driver
install_vulkan() {
    if [ "${SBP_SKIP_SYSTEM:-0}" = "1" ]; then say "SBP_SKIP_SYSTEM=1: not touching system packages"; return; fi
    if have_nvidia_gpu; then
        say "NVIDIA GPU found: SAPIEN renders through the NVIDIA driver's Vulkan ICD (install libnvidia-gl if rendering fails)"
        return
    fi
    command -v dpkg-query >/dev/null 2>&1 || die "no dpkg: this script knows Debian and Ubuntu; install Mesa lavapipe >= $MIN_MESA (mesa-vulkan-drivers) with your package manager and set SBP_SKIP_SYSTEM=1"
    local have; have="$(installed_mesa_vulkan)"
    if [ -n "$have" ] && version_ge "$have" "$MIN_MESA" && dpkg-query -W libvulkan1 >/dev/null 2>&1; then
        say "Mesa lavapipe $have already installed (>= $MIN_MESA): CPU Vulkan rendering is available"
        return
    fi
    # shellcheck disable=SC1091
    . /etc/os-release
    local target=()
    case "${ID:-}:${VERSION_CODENAME:-}" in
        debian:bookworm)
            say "Debian 12: installing mesa-vulkan-drivers from bookworm-backports (Debian 12's own Mesa 22 lacks VK_KHR_external_semaphore_fd)"
            if ! grep -rqs "bookworm-backports" /etc/apt/sources.list /etc/apt/sources.list.d/; then
                echo "deb http://deb.debian.org/debian bookworm-backports main" | as_root tee /etc/apt/sources.list.d/bookworm-backports.list >/dev/null
            fi
            target=(-t bookworm-backports)
            ;;
        debian:*|ubuntu:*)
            say "${PRETTY_NAME:-$ID}: installing mesa-vulkan-drivers from the distribution"
            ;;
        *)
            die "unknown distribution '${ID:-?}': install Mesa lavapipe >= $MIN_MESA (mesa-vulkan-drivers) and libvulkan1 yourself, then rerun with SBP_SKIP_SYSTEM=1"
            ;;
    esac
    as_root apt-get update -qq
    DEBIAN_FRONTEND=noninteractive as_root apt-get install -y -qq "${target[@]}" mesa-vulkan-drivers libvulkan1 >/dev/null
    have="$(installed_mesa_vulkan)"
    version_ge "${have:-0}" "$MIN_MESA" || die "installed Mesa ${have:-none} is older than $MIN_MESA; SAPIEN will fail with 'failed to find a rendering device'. Install a newer mesa-vulkan-drivers (e.g. from your distribution's backports) and rerun."
    say "installed Mesa lavapipe $have"
}

# ---------------------------------------------------------------- 2. Python environment
install_python() {
    "$PYTHON" -c 'import sys; sys.exit(sys.version_info < (3, 10))' || die "$PYTHON is older than Python 3.10"
    if [ ! -x .venv/bin/python ]; then
        say "creating .venv with $("$PYTHON" --version)"
        "$PYTHON" -m venv .venv || die "could not create a venv (on Debian/Ubuntu: apt-get install python3-venv)"
    fi
    local pip=(.venv/bin/python -m pip install --quiet --disable-pip-version-check)
    if ! .venv/bin/python -c 'import torch' >/dev/null 2>&1; then
        local extra=()
        [ -n "${TORCH_INDEX_URL:-}" ] && extra=(--extra-index-url "$TORCH_INDEX_URL")
        if have_nvidia_gpu; then say "installing $TORCH_SPEC (CUDA build: NVIDIA GPU found)"
        else say "installing $TORCH_SPEC (CPU: no NVIDIA GPU found)"; fi
        "${pip[@]}" "${extra[@]}" "$TORCH_SPEC"
    fi
    say "installing sbp-rl[dev] into .venv"
    "${pip[@]}" -e ".[dev]"
}

# ---------------------------------------------------------------- 3. proof: one RGB-D frame
render_check() {
    say "rendering one RGB-D frame of PickCube-v1"
    .venv/bin/sbp-rl render --env-id PickCube-v1 --out runs/setup_check.png
    say "done: rendered runs/setup_check.png; activate with 'source .venv/bin/activate'"
}

install_vulkan
install_python
render_check
