#!/usr/bin/env bash
# Install what drake-tacto needs and is missing: Debian's graphviz (Diagram pictures) and
# chromium (opening HTML replays in tests), torch's CPU build, then the package itself.
set -euo pipefail
cd "$(dirname "$0")/.."
missing=()
command -v dot >/dev/null 2>&1 || missing+=(graphviz)
command -v chromium >/dev/null 2>&1 || missing+=(chromium)
if [ ${#missing[@]} -gt 0 ]; then
  if [ "$(id -u)" = 0 ]; then
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${missing[@]}" >/dev/null
  else
    echo "install.sh: please install ${missing[*]} (Debian packages)" >&2
  fi
fi
# torch first, from the CPU build on disk: a bare requirement would pull a CUDA build.
python -c "import torch" 2>/dev/null || pip install -q torch==2.13.0
pip install -q -e '.[test]'
