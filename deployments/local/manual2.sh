#!/usr/bin/env bash
# What `mcnd launch --agents 2` does, by hand: two `mcnd start` daemons with explicit
# loopback endpoints (agent 1 listens on P1, agent 2 listens on P2 and dials P1).
#
#   deployments/local/manual2.sh DATA_DIR [RUN]     # DATA_DIR holds agent1/ and agent2/
set -euo pipefail
cd "$(dirname "$0")/../.."
DATA="${1:?usage: manual2.sh DATA_DIR [RUN]}"; RUN="${2:-runs/manual2}"
P1="${P1:-7451}"; P2="${P2:-7452}"; BUDGET="${BUDGET:-250kB/s}"
MCND="${MCND:-.venv/bin/mcnd}"
mkdir -p "$RUN"
"$MCND" start --agent 1 --data "$DATA/agent1" --out "$RUN" --budget "$BUDGET" \
  --listen "tcp/127.0.0.1:$P1" --connect "tcp/127.0.0.1:$P2" --linger 10 >"$RUN/agent1.log" 2>&1 &
A1=$!
"$MCND" start --agent 2 --data "$DATA/agent2" --out "$RUN" --budget "$BUDGET" \
  --listen "tcp/127.0.0.1:$P2" --connect "tcp/127.0.0.1:$P1" --linger 10 >"$RUN/agent2.log" 2>&1 &
A2=$!
trap 'kill -TERM $A1 $A2 2>/dev/null || true' INT TERM
sleep 3 && "$MCND" status --connect "tcp/127.0.0.1:$P1" || true
rc=0; wait $A1 || rc=$?; wait $A2 || rc=$?
"$MCND" report "$RUN"
exit $rc
