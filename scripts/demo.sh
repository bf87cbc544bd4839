#!/usr/bin/env bash
# The main job on the embedded default: a synthetic 2-agent scene, agents on loopback.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-runs/demo}
MCND=.venv/bin/mcnd
mkdir -p "$OUT"
echo "== synthesising a 2-agent room scene under $OUT/scene"
$MCND synth "$OUT/scene" --agents 2 --frames 60 --size 320x240 --seed 0
for a in "$OUT"/scene/agent*; do $MCND info "$a"; done
