#!/usr/bin/env bash
# Create (if missing) the repository's Python virtual environment at .venv and
# install training/requirements.txt (the model toolkit) and deploy/requirements.txt
# (the Helm chart's offline validation) into it. Idempotent: a stamp file holding the
# hash of the requirements file skips the install when nothing changed.
#
# Usage: scripts/setup-python.sh            (from anywhere inside the repo)
# Env:   PYTHON=python3.11  interpreter used to create the venv (default python3)
set -euo pipefail

repo_root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
venv_dir="${repo_root}/.venv"
requirements=("${repo_root}/training/requirements.txt" "${repo_root}/deploy/requirements.txt")
stamp="${venv_dir}/.requirements.sha256"
python_bin="${PYTHON:-python3}"

if [[ ! -x "${venv_dir}/bin/python" ]]; then
    echo "setup-python: creating ${venv_dir}"
    "${python_bin}" -m venv "${venv_dir}"
fi

wanted_hash="$(cat "${requirements[@]}" | sha256sum | cut -d' ' -f1)"
if [[ -f "${stamp}" && "$(cat "${stamp}")" == "${wanted_hash}" ]]; then
    echo "setup-python: requirements up to date (${wanted_hash:0:12})"
    exit 0
fi

echo "setup-python: installing ${requirements[*]}"
"${venv_dir}/bin/python" -m pip install --quiet --upgrade pip
for file in "${requirements[@]}"; do
    "${venv_dir}/bin/python" -m pip install --quiet -r "${file}"
done
echo "${wanted_hash}" > "${stamp}"
echo "setup-python: done"
