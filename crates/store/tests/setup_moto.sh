#!/usr/bin/env bash
# Installs moto's S3 server (PyPI `moto[server]`) into a virtual environment for the store's S3
# blob tests, and prints the path of its `moto_server` executable. Idempotent: a second run only
# prints the path. The tests look for the server in $SQUEEZEPOSE_MOTO_SERVER, then in this venv,
# then on PATH, start it on a free loopback port themselves, and skip loudly when none starts.
#
#   bash crates/store/tests/setup_moto.sh            # venv at ~/.cache/squeezepose-moto-venv
#   SQUEEZEPOSE_MOTO_VENV=/some/dir bash crates/store/tests/setup_moto.sh
set -euo pipefail
venv="${SQUEEZEPOSE_MOTO_VENV:-$HOME/.cache/squeezepose-moto-venv}"
if [ ! -x "$venv/bin/moto_server" ]; then
    python3 -m venv "$venv"
    "$venv/bin/pip" install --quiet --disable-pip-version-check 'moto[server]>=5,<6'
fi
"$venv/bin/moto_server" --help >/dev/null
echo "$venv/bin/moto_server"
