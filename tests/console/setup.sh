#!/usr/bin/env bash
# Installs playwright-core (npm; it drives Debian's Chromium, it downloads no browser) for the
# console's browser test, and prints its node_modules folder as the only line on stdout.
# Idempotent. The test also needs node and /usr/bin/chromium (apt-get install chromium).
#
#   bash tests/console/setup.sh     # in ${XDG_CACHE_HOME:-~/.cache}/squeezepose-playwright
set -euo pipefail
dir="${SQUEEZEPOSE_PLAYWRIGHT_DIR:-${XDG_CACHE_HOME:-$HOME/.cache}/squeezepose-playwright}"
if [ ! -f "$dir/node_modules/playwright-core/package.json" ]; then
    mkdir -p "$dir"
    npm install --prefix "$dir" --no-audit --no-fund --silent playwright-core@1.64.1 >&2
fi
echo "$dir/node_modules"
