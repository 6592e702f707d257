#!/usr/bin/env bash
# The system packages the test command needs beyond python3, installed where missing (Debian,
# apt; as root or through sudo): python3-venv (for `python3 -m venv`) and chromium (the viewer's
# tests drive Debian's chromium through Playwright, whose own browser download cannot work
# offline). Run by the README's test command and so by .ci/run.
set -euo pipefail

missing=()
# venv needs ensurepip and its bundled pip, which Debian ships in python3-venv
python3 -c 'import ensurepip; ensurepip.version()' >/dev/null 2>&1 || missing+=(python3-venv)
[ -x /usr/bin/chromium ] || missing+=(chromium)
[ ${#missing[@]} -eq 0 ] && exit 0

echo "installing ${missing[*]} (apt)" >&2
sudo=""
[ "$(id -u)" -eq 0 ] || sudo="sudo"
$sudo apt-get update -qq
DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq "${missing[@]}" >/dev/null
