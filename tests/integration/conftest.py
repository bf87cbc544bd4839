"""The `netns` fixture: two network namespaces joined by a veth pair
(deployments/faults/netns.sh, see netutil.NetNS), torn down after the test even when
it fails; skipped with the reason where root, iproute2 or `ip netns` are missing."""

from __future__ import annotations

import os

import pytest

from tests.integration.netutil import NetNS, netns_skip_reason


@pytest.fixture
def netns():
    reason = netns_skip_reason()
    if reason:
        pytest.skip(reason)
    pid = os.getpid()
    subnet = f"10.{200 + pid % 50}.{pid % 250}"
    ns = NetNS(
        subnet, {**os.environ, "MCND_NS_PREFIX": f"mt{pid % 100000}", "MCND_NS_SUBNET": subnet}
    )
    r = ns("up", check=False)
    if r.returncode != 0:
        ns("down", check=False)
        pytest.skip(f"cannot create namespaces: {r.stderr.strip()}")
    try:
        yield ns
    finally:  # the nftables tables and qdiscs live in the namespaces: they go with them
        ns("down", check=False)
