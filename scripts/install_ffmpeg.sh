#!/usr/bin/env bash
# FFmpeg's shared libraries for LeRobot's video decoding (torchcodec), idempotently.
# Without them torchcodec cannot load and every LeRobot import prints a traceback before falling
# back to PyAV. Debian / Ubuntu with apt as root (or sudo); elsewhere it says so in one line and
# the project still works (PyAV decodes the videos).  Run: bash scripts/install_ffmpeg.sh
set -uo pipefail
libs_present() { ldconfig -p 2>/dev/null | grep -q "libavutil.so.5[6-9]\|libavutil.so.60"; }
if libs_present; then exit 0; fi
sudo=""
if [ "$(id -u)" -ne 0 ]; then
  if command -v sudo >/dev/null 2>&1 && sudo -n true 2>/dev/null; then sudo="sudo"; else
    echo "install_ffmpeg: no root: FFmpeg's libraries not installed; LeRobot's video decoding falls back to PyAV" >&2; exit 0
  fi
fi
if ! command -v apt-get >/dev/null 2>&1; then
  echo "install_ffmpeg: no apt-get: install FFmpeg 4-8 shared libraries for torchcodec, or video decoding falls back to PyAV" >&2
  exit 0
fi
echo "install_ffmpeg: apt-get install FFmpeg's shared libraries (torchcodec video decoding)"
$sudo apt-get update -q >/dev/null 2>&1
# the libraries only (no ffmpeg CLI): whatever versions this release ships
pkgs=$(apt-cache pkgnames 2>/dev/null | grep -E '^lib(avutil|avcodec|avformat|avdevice|avfilter|swscale|swresample)[0-9]+$' | sort -V)
if [ -z "$pkgs" ] || ! DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -q --no-install-recommends $pkgs >/dev/null 2>&1 \
    || ! libs_present; then
  echo "install_ffmpeg: could not install FFmpeg's libraries; LeRobot's video decoding falls back to PyAV" >&2
fi
exit 0
