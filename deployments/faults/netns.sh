#!/usr/bin/env bash
# Two network namespaces joined by a veth pair, for fault-injection runs of two agents.
#
#   netns.sh up                 create <prefix>-a (10.77.0.1) and <prefix>-b (10.77.0.2)
#   netns.sh shape RATE [BURST] [LATENCY]
#                               tbf on both ends, e.g. shape 1mbit 32kbit 400ms
#   netns.sh unshape            remove the tbf qdiscs
#   netns.sh loss PCT           nftables: drop PCT % of packets a->b and b->a (random)
#   netns.sh partition          nftables: drop everything between a and b
#   netns.sh heal               remove the nftables rules (loss/partition)
#   netns.sh drops              packets the nftables rules dropped so far: "a N" and "b N"
#   netns.sh stats              tc -s qdisc of both ends (bytes the kernel sent)
#   netns.sh exec a|b CMD...    run CMD inside namespace a or b
#   netns.sh down               delete the namespaces (and the veth pair with them)
#
# Environment: MCND_NS_PREFIX (default mcnd), MCND_NS_SUBNET (default 10.77.0; the
# addresses are private and exist only inside the namespaces). Needs root, iproute2
# (ip, tc) and nftables (apt-get install nftables).
#
# Example: two agents across a 1 Mbit/s link that loses 5 % of its packets:
#   sudo deployments/faults/netns.sh up
#   sudo deployments/faults/netns.sh shape 1mbit
#   sudo deployments/faults/netns.sh loss 5
#   sudo deployments/faults/netns.sh exec a .venv/bin/mcnd start --agent 1 --data D/agent1 \
#        --listen tcp/10.77.0.1:7447 --out runs/faults &
#   sudo deployments/faults/netns.sh exec b .venv/bin/mcnd start --agent 2 --data D/agent2 \
#        --listen tcp/10.77.0.2:7447 --connect tcp/10.77.0.1:7447 --out runs/faults &
#   sudo deployments/faults/netns.sh partition; sleep 20; sudo deployments/faults/netns.sh heal
#   sudo deployments/faults/netns.sh stats; sudo deployments/faults/netns.sh down
set -euo pipefail

P="${MCND_NS_PREFIX:-mcnd}"
NET="${MCND_NS_SUBNET:-10.77.0}"
NA="$P-a" NB="$P-b"
VA="${P:0:8}-va" VB="${P:0:8}-vb"   # interface names are at most 15 characters
IPA="$NET.1" IPB="$NET.2"

die() { echo "netns.sh: $*" >&2; exit 1; }
need() { command -v "$1" >/dev/null || die "$1 not found ($2)"; }
in_ns() { local ns="$1"; shift; ip netns exec "$ns" "$@"; }
ns_of() { case "$1" in a) echo "$NA" ;; b) echo "$NB" ;; *) die "namespace must be a or b, got $1" ;; esac; }

[ "$(id -u)" = 0 ] || die "must run as root"
need ip "install iproute2"

cmd="${1:-}"; shift || true
case "$cmd" in
  up)
    ip netns add "$NA"
    ip netns add "$NB"
    ip link add "$VA" type veth peer name "$VB"
    ip link set "$VA" netns "$NA"
    ip link set "$VB" netns "$NB"
    in_ns "$NA" ip addr add "$IPA/24" dev "$VA"
    in_ns "$NB" ip addr add "$IPB/24" dev "$VB"
    for ns in "$NA" "$NB"; do in_ns "$ns" ip link set lo up; done
    in_ns "$NA" ip link set "$VA" up
    in_ns "$NB" ip link set "$VB" up
    echo "$NA: $IPA ($VA)  <->  $NB: $IPB ($VB)"
    ;;
  shape)
    need tc "install iproute2"
    rate="${1:?shape RATE [BURST] [LATENCY], e.g. 1mbit}"; burst="${2:-32kbit}"; lat="${3:-400ms}"
    in_ns "$NA" tc qdisc replace dev "$VA" root tbf rate "$rate" burst "$burst" latency "$lat"
    in_ns "$NB" tc qdisc replace dev "$VB" root tbf rate "$rate" burst "$burst" latency "$lat"
    ;;
  unshape)
    in_ns "$NA" tc qdisc del dev "$VA" root 2>/dev/null || true
    in_ns "$NB" tc qdisc del dev "$VB" root 2>/dev/null || true
    ;;
  loss|partition)
    need nft "apt-get install nftables"
    if [ "$cmd" = loss ]; then
      pct="${1:?loss PCT}"
      rule="numgen random mod 100 < $pct counter drop"
      # one TCP segment a packet: the output hook sees veth's GSO packets (up to 64 kB,
      # ~45 segments) as one, and dropping those is not PCT % of the packets on a wire
      in_ns "$NA" ip link set dev "$VA" gso_max_size 1500 gso_max_segs 1
      in_ns "$NB" ip link set dev "$VB" gso_max_size 1500 gso_max_segs 1
    else
      rule="counter drop"
    fi
    for pair in "$NA:$IPB" "$NB:$IPA"; do
      ns="${pair%%:*}" peer="${pair#*:}"
      in_ns "$ns" nft delete table inet mcnd_faults 2>/dev/null || true
      in_ns "$ns" nft add table inet mcnd_faults
      in_ns "$ns" nft add chain inet mcnd_faults out '{ type filter hook output priority 0; }'
      in_ns "$ns" nft add rule inet mcnd_faults out ip daddr "$peer" $rule
    done
    ;;
  heal)
    for ns in "$NA" "$NB"; do in_ns "$ns" nft delete table inet mcnd_faults 2>/dev/null || true; done
    ;;
  drops)
    need nft "apt-get install nftables"
    for side in a b; do
      n=$(in_ns "$(ns_of $side)" nft list table inet mcnd_faults 2>/dev/null \
          | sed -n 's/.*counter packets \([0-9]*\).*/\1/p' | head -1)
      echo "$side ${n:-0}"
    done
    ;;
  stats)
    echo "== $NA ($VA)"; in_ns "$NA" tc -s qdisc show dev "$VA"
    echo "== $NB ($VB)"; in_ns "$NB" tc -s qdisc show dev "$VB"
    ;;
  exec)
    ns="$(ns_of "${1:?exec a|b CMD...}")"; shift
    exec ip netns exec "$ns" "$@"
    ;;
  down)
    ip netns del "$NA" 2>/dev/null || true
    ip netns del "$NB" 2>/dev/null || true
    ;;
  *)
    sed -n '2,18p' "$0" | sed 's/^# \{0,1\}//'
    [ -z "$cmd" ] || exit 2
    ;;
esac
