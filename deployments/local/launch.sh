#!/usr/bin/env bash
# N agents on this machine: a synthetic scene split between them, `mcnd launch`
# (explicit loopback endpoints on free ports, multicast off), then `mcnd report`.
#
#   deployments/local/launch.sh 2                 # 2 agents, 250 kB/s per link
#   BUDGET=100kB/s FRAMES=40 deployments/local/launch.sh 4
#
# Environment: OUT (default runs/local<N>), BUDGET (250kB/s), FRAMES (60 per agent),
# SIZE (320x240), SCENE (room; apartment for 4 agents), PRESET (cpu).
# Extra arguments go to `mcnd launch` (e.g. --set mapping.iters=5).
set -euo pipefail
cd "$(dirname "$0")/../.."
N="${1:?usage: launch.sh N [mcnd launch options]}"; shift
OUT="${OUT:-runs/local$N}"
DATA="$OUT/data"
MCND="${MCND:-.venv/bin/mcnd}"
if [ ! -d "$DATA/agent$N" ]; then
  scene="${SCENE:-$([ "$N" -gt 2 ] && echo apartment || echo room)}"
  "$MCND" synth "$DATA" --agents "$N" --frames "${FRAMES:-60}" --size "${SIZE:-320x240}" --scene "$scene"
fi
"$MCND" launch --agents "$N" --data "$DATA" --budget "${BUDGET:-250kB/s}" \
  --preset "${PRESET:-cpu}" --out "$OUT/run" "$@"
"$MCND" report "$OUT/run"
