#!/usr/bin/env bash
# Installs the validator of the Kubernetes manifests (PyPI `kubernetes-validate`, with the 1.32
# schemas, and `pyyaml`) into a virtual environment, and prints the path of its python on stdout,
# as the only line there (diagnostics go to stderr). Idempotent: a second run only prints the path.
# `deploy/k8s/check.py` runs with that python; it also needs `kubectl` (kustomize is built in).
#
#   bash deploy/k8s/setup.sh                  # venv at ${XDG_CACHE_HOME:-~/.cache}/squeezepose-k8s-venv
#   SQUEEZEPOSE_K8S_VENV=/some/dir bash deploy/k8s/setup.sh
#   "$(bash deploy/k8s/setup.sh)" deploy/k8s/check.py
set -euo pipefail
venv="${SQUEEZEPOSE_K8S_VENV:-${XDG_CACHE_HOME:-$HOME/.cache}/squeezepose-k8s-venv}"
py="$venv/bin/python"
probe='import kubernetes_validate, yaml, importlib.metadata as m; assert m.version("kubernetes-validate") == "1.37.0"'
if ! { [ -x "$py" ] && "$py" -c "$probe" 2>/dev/null; }; then
    python3 -m venv "$venv" >&2
    "$venv/bin/pip" install --quiet --disable-pip-version-check \
        'kubernetes-validate==1.37.0' 'pyyaml>=6,<7' >&2
fi
"$py" -c "$probe" >&2
echo "$py"
