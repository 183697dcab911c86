#!/usr/bin/env bash
# On the GPU machine, after the staging calls of tools/lent-gpu/wheels.sh copied their parts into /tmp/wp:
# check warp's parts against their sha256, unpack warp-lang into /tmp/site, pip-install the other wheels there.
# Idempotent: a second run on the same machine does nothing. Use with `export PYTHONPATH=/tmp/site:$PWD`.
set -euo pipefail
if python3 -c "import sys; sys.path.insert(0, '/tmp/site'); import warp, zarr" 2>/dev/null; then
  echo "gpu_install: /tmp/site already holds warp and zarr"; exit 0
fi
cd /tmp/wp
cat warp.part* > warp.tar.xz
sha256sum -c warp.sha256
mkdir -p /tmp/site
python3 -c "import tarfile; tarfile.open('warp.tar.xz').extractall('/tmp/site')"
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --target /tmp/site /tmp/wp/*.whl
rm warp.tar.xz
echo "gpu_install: done"
