#!/bin/bash
# A new user's first run: fresh venv, pip install of this tree, empty numba cache,
# `peelnet run networks/single_channel.toml` (plots included); then two warm runs.
# Writes benchmarks/results/cold_start.json (wall times and peelnet's compile figure).
#
#     bash benchmarks/cold_start.sh        # ~2 minutes
set -euo pipefail
ROOT="$(cd "$(dirname "$0")/.." && pwd)"
WORK=/tmp/cold_work
rm -rf "$WORK/venv" "$WORK/usercache" "$WORK/run"
mkdir -p "$WORK"
python -m venv "$WORK/venv"
"$WORK/venv/bin/python" -m pip install -q "$ROOT" 2>&1 | grep -v WARNING || true
mkdir -p "$WORK/run" && cd "$WORK/run"
cp -r "$ROOT"/networks .
export NUMBA_CACHE_DIR="$WORK/usercache"
for k in 1 2 3; do
  /usr/bin/time -f "run $k wall %e s" "$WORK/venv/bin/peelnet" run networks/single_channel.toml \
    > "$WORK/run/out$k.txt" 2>&1 || true
  tail -1 "$WORK/run/out$k.txt"
done
python - "$ROOT" "$WORK/run" <<'EOF'
import json, os, re, subprocess, sys
root, run = sys.argv[1], sys.argv[2]
rows = []
for k in (1, 2, 3):
    text = open(f"{run}/out{k}.txt").read()
    wall = float(re.search(r"run \d wall ([0-9.]+) s", text).group(1))
    m = re.search(r"compile/cache load ([0-9.]+) s", text)
    rows.append({"run": k, "wall_s": wall, "compile_s": float(m.group(1)) if m else None})
commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=root, capture_output=True,
                        text=True).stdout.strip()
out = {"command": "bash benchmarks/cold_start.sh", "commit": commit,
       "case": "peelnet run networks/single_channel.toml, fresh venv, empty numba cache",
       "load": list(os.getloadavg()), "runs": rows}
with open(f"{root}/benchmarks/results/cold_start.json", "w") as f:
    json.dump(out, f, indent=1)
print(json.dumps(out))
EOF
