#!/usr/bin/env bash
# The main job on the embedded default: a synthetic 2-agent scene, two agent
# daemons on loopback (real tracking + mapping, real zenoh links under a
# budget), then the per-link report and the scores against the ground truth.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-runs/demo}
FRAMES=${DEMO_FRAMES:-100}
BUDGET=${DEMO_BUDGET:-250kB/s}
MCND=.venv/bin/mcnd
export OPENBLAS_NUM_THREADS=${OPENBLAS_NUM_THREADS:-1}
mkdir -p "$OUT"
# wall and CPU (user+sys of the finished child processes, from `times`) seconds of each stage
cpu_s() {  # `times` in this shell (not a subshell: a fork has no children yet)
  times > "$OUT/.times"
  awk 'NR==2{n=split($0,f," "); t=0; for(i=1;i<=n;i++){split(f[i],m,/[ms]/); t+=m[1]*60+m[2]} print t}' "$OUT/.times"
}
T0=$(date +%s.%N); TS=$T0; cpu_s > "$OUT/.cpu"; CS=$(cat "$OUT/.cpu")
stage_done() {
  local now cpu; now=$(date +%s.%N); cpu_s > "$OUT/.cpu"; cpu=$(cat "$OUT/.cpu")
  awk -v a="$TS" -v b="$now" -v c="$T0" -v u="$CS" -v v="$cpu" -v s="$1" \
    'BEGIN{printf "   (%s: %.1f s wall, %.1f s CPU; %.1f s wall so far)\n", s, b-a, v-u, b-c}'
  TS=$now; CS=$cpu
}

echo "== 1/4 synthesising a 2-agent room ($FRAMES frames each, 320x240, kinect-like depth noise) under $OUT/scene"
# the scene is deterministic: a later demo into the same OUT reuses it when the synth
# arguments and mcnd/data/ are unchanged (rm -rf OUT/scene makes it again)
SYNTH=(--agents 2 --frames "$FRAMES" --size 320x240 --noise kinect --seed 0)
KEY="${SYNTH[*]} $(cat mcnd/data/*.py | md5sum | cut -c1-16)"
if [ -f "$OUT/.scene_key" ] && [ "$(cat "$OUT/.scene_key")" = "$KEY" ] \
  && [ -f "$OUT/scene/agent2/traj.txt" ] && [ -f "$OUT/scene/mesh.ply" ]; then
  echo "   (reusing $OUT/scene: the same synth arguments and code made it)"
else
  rm -f "$OUT/.scene_key"
  $MCND synth "$OUT/scene" "${SYNTH[@]}"
  echo "$KEY" > "$OUT/.scene_key"
fi
stage_done synth

echo "== 2/4 launching 2 agent daemons on loopback, $BUDGET per link, each in its own frame (tracker + mapper, descriptors, poses, loop checks, then weight deltas)"
rm -rf "$OUT/swarm"
# speed (issue 12): one keyframe rendered at the end (renders/, PSNR) instead of 5, no
# resume state (the demo does not resume; it cost 2-4 s of each daemon's CPU a run) and
# no global_mesh.ply of agent 2 (only agent 1's is scored below; agent 2's was the last
# work of the launch); none changes a score. DEMO_SET="k=v k=v" adds (or overrides) keys.
# Faster at a small cost, measured on this demo: mapping.first_iters=50 (-10 % daemon
# CPU, global-mesh CR -0.2 %) and mapping.rays=768 (-5 %, CR -0.1 %)
SPEED=(--set mapping.eval_views=1 --set agent.resume_every_s=0 --set-agent 2:fusion.global_mesh=false)
for kv in ${DEMO_SET:-}; do SPEED+=(--set "$kv"); done
# the mesh scores run in the background (each is one process on one core); their output
# is printed in order below. An agent's own mesh score needs only its mesh.ply (written
# once, by a rename, after traj.txt) and the scene: it starts as soon as that file is
# there, on the cores the daemons leave idle while agent 1 still distils, renders and
# makes the global mesh (its CPU counts in the stage where it ends)
S="$OUT/.scores"
rm -rf "$S" && mkdir -p "$S"
mesh_score() {  # mesh_score K: agent K's own mesh against the GT, in the background
  $MCND eval mesh "$OUT/swarm/agent$1/mesh.ply" "$OUT/scene/mesh.ply" \
    --cams "$OUT/scene/cam.json" --traj "$OUT/scene/agent$1/traj.txt" \
    --align "$OUT/swarm/agent$1/traj.txt:$OUT/scene/agent$1/traj.txt" > "$S/mesh$1.txt" 2>&1 &
  echo $! > "$S/mesh$1.pid"
}
$MCND launch --agents 2 --data "$OUT/scene" --budget "$BUDGET" --out "$OUT/swarm" --linger 10 \
  "${SPEED[@]}" &
LAUNCH=$!
# a background job ignores Ctrl-C: pass it on (launch stops its daemons, which flush)
trap 'kill -TERM "$LAUNCH" 2>/dev/null; wait "$LAUNCH" || true; exit 130' INT TERM
while kill -0 "$LAUNCH" 2>/dev/null; do
  for k in 1 2; do
    if [ ! -f "$S/mesh$k.pid" ] && [ -f "$OUT/swarm/agent$k/mesh.ply" ]; then
      mesh_score "$k"
    fi
  done
  sleep 0.2
done
wait "$LAUNCH"
trap - INT TERM
stage_done launch

echo "== 3/4 per-link bandwidth report (plots under $OUT/swarm/plots/)"
$MCND report "$OUT/swarm"
stage_done report

echo "== 4/4 scores against the ground truth"
echo "-- inter-agent registration (each agent started in its own frame; frames.json)"
.venv/bin/python - "$OUT/swarm" <<'PY'
import json, sys
for k in (1, 2):
    d = json.load(open(f"{sys.argv[1]}/agent{k}/frames.json"))
    c = d["counts"]
    print(f"agent {k}: global frame of agent {d['root']}, component {d['component']}, "
          f"{len(d['edges'])} edges, checks {c['checks']} accepted {c['accepted']} "
          f"rejected {c['rejected']}, first accepted loop at {c['first_accept_s']} s")
PY
# the mesh scores (agent 2's may have started in the launch stage) and the one-page report
# run in the background, side by side
for k in 1 2; do
  [ -f "$S/mesh$k.pid" ] || mesh_score "$k"
done
if [ -f "$OUT/swarm/agent1/global_mesh.ply" ]; then
  $MCND eval mesh "$OUT/swarm/agent1/global_mesh.ply" "$OUT/scene/mesh.ply" \
    --cams "$OUT/scene/cam.json" --traj "$OUT/scene/agent1/traj.txt" "$OUT/scene/agent2/traj.txt" \
    --align "$OUT/swarm/agent1/global_traj.txt:$OUT/scene/agent1/traj.txt" \
    --align "$OUT/swarm/agent2/global_traj.txt:$OUT/scene/agent2/traj.txt" > "$S/global.txt" 2>&1 &
  echo $! > "$S/global.pid"
fi
$MCND report "$OUT/swarm" --html --gt "$OUT/scene" --no-plots > /dev/null 2> "$S/html.txt" &
echo $! > "$S/html.pid"
show() {  # show NAME: wait for that background job, print its output, pass on its exit code
  local rc=0
  wait "$(cat "$S/$1.pid")" || rc=$?
  cat "$S/$1.txt"
  return $rc
}
echo "-- global ATE: both agents' global_traj.txt, ONE SE(3) alignment for both"
$MCND eval traj "$OUT/swarm/agent1/global_traj.txt" "$OUT/scene/agent1/traj.txt" \
  "$OUT/swarm/agent2/global_traj.txt" "$OUT/scene/agent2/traj.txt"
for k in 1 2; do
  echo "-- agent $k trajectory in its own frame (ATE, SE(3)-aligned on its own)"
  $MCND eval traj "$OUT/swarm/agent$k/traj.txt" "$OUT/scene/agent$k/traj.txt"
  echo "-- agent $k mesh (its own frame, moved by its trajectory's SE(3) alignment; culled to what its GT cameras saw)"
  show "mesh$k"
done
if [ -f "$S/global.pid" ]; then
  echo "-- global mesh of agent 1 (its field and agent 2's, blended, in the global frame; ONE alignment from both global trajectories; culled to what both GT camera sets saw)"
  show global
else
  echo "-- no global mesh (the agents did not register)"
fi
echo "-- one-page report: $OUT/swarm/report.html"
show html
stage_done scoring
echo "== done: $OUT/swarm/agent1, $OUT/swarm/agent2 (traj.txt, mesh.ply, links.json, report.json), $OUT/swarm/plots/"
