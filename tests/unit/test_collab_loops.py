"""Two LoopManagers talk through the real codec on keyframes of a synthetic pair, each
agent in its own frame: they find, verify and share one edge, and the global frame."""

from __future__ import annotations

import numpy as np
import pytest

from mcnd.collab.align import rigid_error
from mcnd.collab.checkpacket import extract_features
from mcnd.collab.descriptors import default_model
from mcnd.collab.loops import LoopManager, LoopParams
from mcnd.data import open_sequence
from protocol import decode, encode


class Clock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


@pytest.fixture(scope="module")
def agents(tiny_scene):
    """Per agent: intrinsics, {kf: pose in own frame}, {kf: desc}, {kf: features}, GT origin."""
    out = {}
    model = default_model()
    for k in (1, 2):
        seq = open_sequence(tiny_scene / f"agent{k}")
        gt0 = seq.frame(0).pose
        poses, descs, feats = {}, {}, {}
        for kf, i in enumerate(range(0, len(seq), 3)):
            f = seq.frame(i)
            poses[kf] = np.linalg.inv(gt0) @ f.pose  # own frame: first camera = identity
            descs[kf] = model.describe(f.rgb)
            feats[kf] = extract_features(f.rgb, f.depth, seq.intrinsics)
        out[k] = (seq.intrinsics, poses, descs, feats, gt0)
    return out


def make(agents, k, clock, **kw):
    intr, poses, descs, feats, _ = agents[k]
    m = LoopManager(k, intr, poses.get, LoopParams(**kw), clock)
    for kf in poses:
        m.add_own_keyframe(kf, descs[kf], feats[kf])
    return m


def wire(msg, src):
    """Through the codec, as the daemon sends and receives it."""
    return decode(encode(msg, src, 1), channel="loop").msg


def pump(mgrs, outbox, drop=lambda peer, msg: False):
    """Deliver until quiet; returns every delivered message type."""
    seen = []
    while outbox:
        src, (dst, msg) = outbox.pop(0)
        if dst not in mgrs or drop(dst, msg):
            continue
        seen.append(msg.TYPE)
        outbox += [(dst, o) for o in mgrs[dst].on_message(src, wire(msg, src))]
    return seen


def run(mgrs, clock, rounds=40, drop=lambda peer, msg: False):
    for k, m in mgrs.items():
        for j, other in mgrs.items():
            if j != k:
                ids, descs = _descs(other)
                poses = {i: other.pose_of(i) for i in ids}  # as its kf_desc messages carry
                m.add_peer_keyframes(j, dict(zip(ids, descs, strict=True)), poses)
                m.peer_joined(j)
    seen = []
    for _ in range(rounds):
        clock.t += 0.5
        outbox = [(k, o) for k, m in mgrs.items() for o in m.tick()]
        seen += pump(mgrs, outbox, drop)
    return seen


def _descs(m):
    ids = list(m._own_desc)
    return ids, [m._own_desc[i] for i in ids]


def test_two_agents_register_and_agree_on_agent_1s_frame(agents):
    clock = Clock()
    mgrs = {k: make(agents, k, clock) for k in (1, 2)}
    seen = run(mgrs, clock)
    a, b = mgrs[1], mgrs[2]
    assert a.verified(2) and b.verified(1)
    assert {"loop_req", "check_pkt", "align_res", "loop_ack", "frame_ann"} <= set(seen)
    # both hold the same edges, and agent 2 lives in agent 1's frame
    assert set(a.graph.edges) == set(b.graph.edges)
    for k, e in a.graph.edges.items():
        np.testing.assert_allclose(e.T_ab, b.graph.edges[k].T_ab, atol=1e-9)
    T_gt = np.linalg.inv(agents[1][4]) @ agents[2][4]  # agent 2's frame -> agent 1's
    for m in (a, b):
        assert m.solution.root == 1 and m.solution.component == [1, 2]
        dt, dr = rigid_error(m.solution.T_to_global[2], T_gt)
        assert dt <= 0.02 and dr <= 1.0, (dt, dr)
    np.testing.assert_allclose(a.T_to_global(), np.eye(4))
    # loop traffic stays within the design's budget per pair
    n = a.counts.requests_sent + b.counts.requests_sent
    assert n <= 2 * LoopParams().max_checks
    assert a.counts.packets_served + b.counts.packets_served >= a.counts.checks + b.counts.checks
    doc = b.frames_doc()
    assert doc["registered"] and doc["component"] == [1, 2] and doc["edges"]
    assert doc["counts"]["verified_peers"] == [1]
    # the log says which checks took the weak path (at least those under min_inliers)
    thr = LoopParams().thresholds
    accepted = [rec for rec in a.log + b.log if rec["accepted"]]
    assert accepted
    for rec in accepted:
        assert rec["weak"] or rec["inliers"] >= thr.min_inliers, rec


def test_lost_messages_are_retried_and_repeats_are_idempotent(agents):
    clock = Clock()
    mgrs = {k: make(agents, k, clock, retry_s=1.0) for k in (1, 2)}
    lost = {"check_pkt": 1, "loop_ack": 1}

    def drop(peer, msg):
        if lost.get(msg.TYPE, 0) > 0:
            lost[msg.TYPE] -= 1
            return True
        return False

    run(mgrs, clock, drop=drop)
    a, b = mgrs[1], mgrs[2]
    assert a.verified(2) and b.verified(1)
    retries = a.counts.request_retries + b.counts.request_retries
    assert retries >= 2
    assert a.counts.packets_resent + b.counts.packets_resent >= 1  # same packet, same id
    # the result whose ack was lost was sent twice but applied once
    assert a.counts.results_received + b.counts.results_received > (
        a.counts.results_applied + b.counts.results_applied
    )
    for m in (a, b):  # and nothing is left open: every exchange ended
        d = m.counts_doc()
        assert d["open"] == d["unacked"] == 0 and d["timeouts"] == 0, d


def test_a_forged_or_unsolicited_packet_is_counted_and_ignored(agents):
    clock = Clock()
    a = make(agents, 1, clock)
    _, poses2, _, feats2, _ = agents[2]
    from mcnd.collab.checkpacket import to_packet

    pkt = to_packet(feats2[0], request_id=77, kf_id=0, intrinsics=agents[2][0], pose=poses2[0])
    assert a.on_message(2, wire(pkt, 2)) == []
    assert a.counts.unsolicited == 1 and not a.graph.edges
    # a result for a packet agent 1 never served is forged
    from protocol.messages import AlignmentResult

    res = AlignmentResult(request_id=3, src_kf=0, dst_kf=1, transform=np.eye(4), accepted=True)
    assert a.on_message(2, wire(res, 2)) == []
    assert a.counts.results_forged == 1 and not a.graph.edges and not a.verified(2)


def test_a_peer_that_leaves_abandons_the_registration(agents):
    clock = Clock()
    a = make(agents, 1, clock)
    b = make(agents, 2, clock)
    a.add_peer_keyframes(2, dict(zip(*_descs(b), strict=True)))
    a.peer_joined(2)
    out = a.tick()
    assert [m.TYPE for _, m in out] == ["loop_req"]
    a.peer_left(2)
    assert a.counts.abandoned == 1 and a.tick() == []  # nobody to ask
    clock.t += 100
    assert a.tick() == []


def test_once_registered_the_poses_guide_the_next_checks(agents):
    """After a verified edge, the next candidates are keyframe pairs that look at the same
    place in the shared frame, nearest first, and most of them truly overlap."""
    clock = Clock()
    mgrs = {k: make(agents, k, clock) for k in (1, 2)}
    run(mgrs, clock)
    a = mgrs[1]
    assert a.verified(2)
    own = list(a._own_desc)
    cands = a._guided(2, own, sorted(a._peer_desc[2]))
    assert cands, "the registered pair has keyframes that look at the same place"
    assert all(-c.rel <= 2.0 for c in cands)
    assert [c.rel for c in cands] == sorted((c.rel for c in cands), reverse=True)
    # the geometry agrees on most of them (GT frames: the fixture's poses are GT)
    from mcnd.collab.checkpacket import CheckThresholds, verify_pair

    rng = np.random.default_rng(0)
    ok = [
        verify_pair(agents[1][3][c.my_kf], agents[2][3][c.peer_kf], CheckThresholds(), rng).accepted
        for c in cands[:6]
    ]
    assert sum(ok) >= len(ok) / 2, ok


def test_spent_checks_come_back_with_time(agents):
    """Once keyframes stop, the earned budget still grows with time (check_every_s), so a
    pair whose early checks were all rejected is not stuck for good."""
    clock = Clock()
    a = make(agents, 1, clock, kfs_per_check=1000, check_every_s=10.0)
    _, poses2, descs2, _, _ = agents[2]
    ids = sorted(poses2)
    a.add_peer_keyframes(2, {i: descs2[i] for i in ids}, {i: poses2[i] for i in ids})
    a.peer_joined(2)
    first = a.tick()
    assert [type(m).__name__ for _, m in first] == ["LoopRequest"]
    a._open.clear()  # that check is over (rejected): the one check earned at the start
    clock.t += 1.0
    assert a.tick() == [] and a.counts.idle["budget"] >= 1
    clock.t += 10.0  # no new keyframe, but time passed
    assert [type(m).__name__ for _, m in a.tick()] == ["LoopRequest"]


def test_checks_spread_over_a_sequence_of_known_length(agents):
    """With the sequence's progress known, a pair's checks while it runs are at most an
    even share of it, whatever the wall clock says (an overlap late in the sequence keeps
    its share): one at the start, five of nine at half-way; once it is over, time adds
    checks again (check_every_s)."""
    clock = Clock()
    done = [0.0]
    intr, poses, descs, feats, _ = agents[1]
    params = LoopParams(max_checks=9, kfs_per_check=1, check_every_s=10.0)
    a = LoopManager(1, intr, poses.get, params, clock, progress=lambda: done[0])
    for kf in poses:
        a.add_own_keyframe(kf, descs[kf], feats[kf])
    _, poses2, descs2, _, _ = agents[2]
    ids = sorted(poses2)
    a.add_peer_keyframes(2, {i: descs2[i] for i in ids}, {i: poses2[i] for i in ids})
    a.peer_joined(2)
    assert min(len(poses), len(ids)) >= 9  # keyframes alone would allow all nine

    def checks_until_idle() -> int:
        n = 0
        while True:
            out = [m for _, m in a.tick() if type(m).__name__ == "LoopRequest"]
            if not out:
                return n
            n += len(out)
            a._open.clear()  # that check is over (rejected)

    clock.t += 1000.0  # wall time earns nothing while the sequence runs
    assert checks_until_idle() == 1 and a.counts.idle["budget"] >= 1
    done[0] = 0.5
    assert checks_until_idle() == 4  # 1 + (9 - 1) * 0.5 = 5 in all
    done[0] = 1.0
    assert checks_until_idle() == 4  # over: keyframes and time allow all nine


def _own_copy(agents, k, clock):
    """A manager over a copy of agent k's poses (the test may move them)."""
    intr, poses, descs, feats, _ = agents[k]
    poses = {i: P.copy() for i, P in poses.items()}
    m = LoopManager(k, intr, poses.get, LoopParams(), clock)
    for kf in poses:
        m.add_own_keyframe(kf, descs[kf], feats[kf])
    return m, poses


def test_edges_follow_the_keyframe_poses_after_optimisation(agents):
    """An edge is a camera-to-camera measurement: when agent 2's keyframe poses move (its
    optimisation re-expresses its map by G), T(2 -> global) moves with them on both
    agents, and the camera-level transform of every edge stays what was measured."""
    clock = Clock()
    (a, _), (b, poses2) = _own_copy(agents, 1, clock), _own_copy(agents, 2, clock)
    run({1: a, 2: b}, clock)
    assert a.verified(2) and b.verified(1)
    T_gt = np.linalg.inv(agents[1][4]) @ agents[2][4]
    cams = {k: a._cam[k].copy() for k in a._cam}
    assert cams and set(cams) == set(b._cam)
    from mcnd.geometry.se3 import exp_np

    G = exp_np(np.array([0.05, -0.03, 0.02, 0.0, 0.0, 0.03]))  # 6 cm, 1.7 degrees
    for i in poses2:
        poses2[i] = G @ poses2[i]
    a.set_peer_poses(2, dict(poses2))  # the pose updates agent 2 sends
    outs = a.tick() + b.tick()
    assert any(m.TYPE == "frame_ann" for _, m in outs)  # the change is announced
    for m in (a, b):
        dt, dr = rigid_error(m.solution.T_to_global[2], T_gt @ np.linalg.inv(G))
        assert dt <= 0.02 and dr <= 1.0, (m.agent, dt, dr)
        for k, e in m.graph.edges.items():
            Pa, Pb = m._pose(e.a, e.kf_a), m._pose(e.b, e.kf_b)
            np.testing.assert_allclose(np.linalg.inv(Pa) @ e.T_ab @ Pb, cams[k], atol=1e-6)
    # the stale frame (before this change) would be G's 6 cm off
    assert rigid_error(T_gt, T_gt @ np.linalg.inv(G))[0] > 0.05
    # quiet once it has followed
    assert not any(m.TYPE == "frame_ann" for _, m in a.tick() + b.tick())


def test_a_refinement_replaces_the_edge_and_is_recorded(agents):
    from mcnd.collab.consistency import RefineResult
    from mcnd.geometry.se3 import exp_np

    clock = Clock()
    mgrs = {k: make(agents, k, clock) for k in (1, 2)}
    run(mgrs, clock)
    # agent 2 refines (its T to the global frame moves, so it announces)
    a, b = mgrs[2], mgrs[1]
    todo = a.refine_todo(1)
    assert todo and {k for k, _, _ in todo} == set(a.graph.edges)
    k, kf, T = todo[0]
    e = a.graph.edges[k]
    assert kf == (e.kf_a if e.a == 2 else e.kf_b)
    np.testing.assert_allclose(T, e.T_ab if e.a == 2 else np.linalg.inv(e.T_ab))
    D = exp_np(np.array([0.03, 0.0, 0.0, 0.0, 0.0, 0.0]))
    res = RefineResult(T @ D, T @ D, 2.0, 1.0, 5, True, 0.03, 0.0, 500, 2000, 1.0)
    out = a.set_refinement(k, res)
    assert any(m.TYPE == "frame_ann" for _, m in out)
    np.testing.assert_allclose(a.graph.edges[k].T_ab, T @ D if e.a == 2 else np.linalg.inv(T @ D))
    a.tick()  # re-derivation keeps the refined measurement
    np.testing.assert_allclose(a.graph.edges[k].T_ab, T @ D if e.a == 2 else np.linalg.inv(T @ D))
    # the peer's announcement does not undo it (an own edge follows its own measurement)
    for _, msg in out:
        b.on_message(2, wire(msg, 2))
    a.on_message(1, wire(b._announcement(), 1))
    np.testing.assert_allclose(a.graph.edges[k].T_ab, T @ D if e.a == 2 else np.linalg.inv(T @ D))
    edge = next(x for x in a.frames_doc()["edges"] if (x["a"], x["kf_a"], x["b"], x["kf_b"]) == k)
    assert edge["refined"] and edge["refinement"]["delta_cm"] == 3.0
    assert edge["refinement"]["loss_before"] == 2.0 and edge["refinement"]["loss_after"] == 1.0
    # T_ab_check: the measurement as checked, without the refinement
    assert rigid_error(np.array(edge["T_ab_check"]), np.array(edge["T_ab"]))[0] == pytest.approx(
        0.03, abs=1e-6
    )
    assert k not in {x for x, _, _ in a.refine_todo(1)}
    # a refinement that was not accepted changes nothing but is recorded
    k2 = next((x for x, _, _ in a.refine_todo(1)), None)
    if k2 is not None:
        before = a.graph.edges[k2].T_ab.copy()
        rej = RefineResult(T, T @ D, 1.0, 1.5, 3, False, 0.01, 0.0, 500, 2000, 1.0, "no_gain")
        assert a.set_refinement(k2, rej) == []
        np.testing.assert_allclose(a.graph.edges[k2].T_ab, before)
        doc = next(
            x for x in a.frames_doc()["edges"] if (x["a"], x["kf_a"], x["b"], x["kf_b"]) == k2
        )
        assert doc["refined"] is False and doc["refinement"]["reason"] == "no_gain"
        assert doc["refinement"]["attempts"] == 1
        # tried once: not again, unless a second try is allowed (the daemon's final round)
        assert k2 not in {x for x, _, _ in a.refine_todo(1)}
        assert k2 in {x for x, _, _ in a.refine_todo(1, max_tries=2)}
        assert k not in {x for x, _, _ in a.refine_todo(1, max_tries=2)}  # accepted: done


def test_an_edge_known_only_from_the_announcement_follows_the_poses_too(agents):
    """Every align_res is lost: the server learns its edges from the checker's frame
    announcement, and from then on derives them from the poses like its own."""
    clock = Clock()
    mgrs = {k: make(agents, k, clock, max_tries=1) for k in (1, 2)}
    run(mgrs, clock, drop=lambda peer, msg: msg.TYPE == "align_res")
    a, b = mgrs[1], mgrs[2]
    assert a.graph.edges and b.graph.edges.keys() == a.graph.edges.keys()
    assert b.counts.results_applied == a.counts.results_applied == 0
    for k, e in b.graph.edges.items():
        assert k in b._cam  # camera-level from the announced T and the poses b knows
        np.testing.assert_allclose(e.T_ab, a.graph.edges[k].T_ab, atol=1e-6)


def test_check_features_computed_on_demand_give_the_same_checks(agents):
    """Keyframes added without their check features (features_of computes them when a
    check needs them, once) register exactly as with every keyframe's features given:
    the same checks, matches, inliers and edges, and only the checked keyframes'
    features are ever computed."""
    eager_clock, lazy_clock = Clock(), Clock()
    eager = {k: make(agents, k, eager_clock) for k in (1, 2)}
    asked: dict[int, list[int]] = {1: [], 2: []}

    def lazy_manager(k):
        intr, poses, descs, feats, _ = agents[k]

        def features_of(kf):
            asked[k].append(kf)
            return feats.get(kf)

        m = LoopManager(k, intr, poses.get, LoopParams(), lazy_clock, features_of=features_of)
        for kf in poses:
            m.add_own_keyframe(kf, descs[kf])
        return m

    lazy = {k: lazy_manager(k) for k in (1, 2)}
    assert run(eager, eager_clock) == run(lazy, lazy_clock)
    assert lazy[1].log + lazy[2].log, "checks were made"
    for k in (1, 2):
        assert lazy[k].log == eager[k].log
        assert set(lazy[k].graph.edges) == set(eager[k].graph.edges)
        for key, e in eager[k].graph.edges.items():
            np.testing.assert_array_equal(lazy[k].graph.edges[key].T_ab, e.T_ab)
        assert len(asked[k]) == len(set(asked[k])), "each keyframe's features computed once"
        assert 0 < len(asked[k]) < len(agents[k][1])  # only the checked or served ones
        # a restart keeps what was computed; features_of gives the rest again
        assert set(lazy[k].state_dict()["own_feats"]) == set(asked[k])


def test_a_pair_is_settled_once_no_check_can_follow(agents):
    """settled(peer): verified, nothing open, and no more checks will be asked (enough
    edges or the pair's checks spent); a registered pair with checks and edges to go
    is not."""
    clock = Clock()
    mgrs = {k: make(agents, k, clock, check_every_s=0.5) for k in (1, 2)}  # checks come fast
    assert not mgrs[1].settled(2) and not mgrs[2].settled(1)
    run(mgrs, clock, rounds=60)
    for k, m in mgrs.items():
        assert m.settled(3 - k)
        clock.t += 1000.0  # time earns checks, but none is asked of a settled pair
        assert not [o for _, o in m.tick() if o.TYPE == "loop_req"]
    clock = Clock()
    more = {k: make(agents, k, clock, max_checks=100, enough_edges=100) for k in (1, 2)}
    run(more, clock, rounds=10)
    assert more[1].verified(2) and not more[1].settled(2) and not more[2].settled(1)


def test_peer_descriptors_are_rows_of_one_array_and_thin_past_their_cap():
    """A peer's descriptors: rows of one array (not an array object each), the search's
    stack in id order as the dict's np.stack gave it; past the cap the oldest half is
    thinned to every second keyframe, the newest all kept."""
    from mcnd.collab.loops import PeerDescriptors

    rng = np.random.default_rng(0)
    descs = {int(k): rng.integers(0, 255, 32, dtype=np.uint8) for k in rng.permutation(40)}
    pd = PeerDescriptors()
    for k, d in descs.items():
        pd.update({k: d})
    ids, rows = pd.stacked()
    assert ids.tolist() == sorted(descs) and len(pd) == 40 and 7 in pd and sorted(pd) == list(ids)
    assert np.array_equal(rows, np.stack([descs[k] for k in sorted(descs)]))
    pd.update({7: np.zeros(32, np.uint8)})  # a re-sent keyframe: its row replaced
    assert len(pd) == 40 and not pd[7].any() and pd[7].base is not None  # a row of the array
    capped = PeerDescriptors(cap=16)
    for k in range(40):  # in arrival (= id) order, as a peer sends them
        capped.update({k: descs[k]})
        assert len(capped) <= 16
    ids, rows = capped.stacked()
    assert ids[-5:].tolist() == [35, 36, 37, 38, 39]  # the newest all kept
    assert ids[0] < 8 and capped.thinned == 40 - len(capped)  # the oldest thinned, not all gone
    assert np.array_equal(rows, np.stack([descs[k] for k in ids.tolist()]))


def test_computed_check_features_are_kept_least_recently_used_within_the_cap(agents):
    """Check features features_of computes are kept, at most kept_features (least recently
    used dropped, computed again when needed); given ones are always kept."""
    intr, poses, descs, feats, _ = agents[1]
    calls = []
    m = LoopManager(
        1, intr, poses.get, LoopParams(kept_features=2), Clock(),
        features_of=lambda k: calls.append(k) or feats[k],
    )  # fmt: skip
    ids = sorted(poses)[:4]
    m.add_own_keyframe(ids[0], descs[ids[0]], feats[ids[0]])  # given
    for k in ids[1:]:
        m.add_own_keyframe(k, descs[k])
    for k in (ids[1], ids[2], ids[1], ids[3], ids[1], ids[2], ids[0]):
        assert m._features(k) is feats[k]
    # ids[1] used again before ids[3] came: ids[2] was the least recent, dropped, recomputed
    assert calls == [ids[1], ids[2], ids[3], ids[2]] and m.counts.features_dropped == 2
    assert set(m._own_feats) == {ids[0], ids[1], ids[2]}
