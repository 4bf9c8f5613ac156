#!/bin/bash
# A new user's first run: fresh venv, pip install of this tree, empty numba cache; then two warm runs.
# (a copy of /tmp/scratch/cold.sh pointed at this tree; scratch paths under /tmp/cold_work)
set -euo pipefail
ROOT="$(cd "$(dirname "$0")/.." && pwd)"
rm -rf /tmp/cold_work/venv /tmp/cold_work/usercache /tmp/cold_work/run
python -m venv /tmp/cold_work/venv
/tmp/cold_work/venv/bin/python -m pip install -q "$ROOT" 2>&1 | grep -v WARNING || true
mkdir -p /tmp/cold_work/run && cd /tmp/cold_work/run
cp -r "$ROOT"/networks .
export NUMBA_CACHE_DIR=/tmp/cold_work/usercache
for k in 1 2 3; do
  /usr/bin/time -f "run $k wall %e s" /tmp/cold_work/venv/bin/peelnet run networks/single_channel.toml > /tmp/cold_work/run/out$k.txt 2>&1 || true
  tail -1 /tmp/cold_work/run/out$k.txt
done
