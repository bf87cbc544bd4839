"""The agent-frame pose graph: components, lowest-id root, one wrong edge rejected."""

import numpy as np

from mcnd.collab.align import rigid_error
from mcnd.collab.frames import AgentFrameGraph, InterAgentEdge


def T_of(yaw_deg, t):
    a = np.radians(yaw_deg)
    T = np.eye(4)
    T[:3, :3] = [[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]]
    T[:3, 3] = t
    return T


def jitter(T, rng, m=0.003, deg=0.2):
    return T @ T_of(rng.normal(0, deg), rng.normal(0, m, 3))


# ground truth: X[k] = agent k's frame -> agent 1's frame
X = {1: np.eye(4), 2: T_of(30, [1, 0, 0]), 3: T_of(-60, [0, 2, 0.5]), 4: T_of(90, [3, 1, 0])}


def edge(a, b, kf, rng, wrong=False, inliers=40):
    T_ab = np.linalg.inv(X[a]) @ X[b]  # b's frame -> a's
    if wrong:
        T_ab = T_ab @ T_of(25, [0.8, -0.5, 0])
    return InterAgentEdge(a, kf, b, kf + 100, jitter(T_ab, rng), inliers, 0.004)


def check(sol, agents, tol_m=0.02, tol_deg=1.0):
    for k in agents:
        dt, dr = rigid_error(sol.T_to_global[k], X[k])
        assert dt < tol_m and dr < tol_deg, (k, dt, dr)


def test_chain_of_three_ends_in_agent_1s_frame_from_every_agent():
    rng = np.random.default_rng(0)
    g = AgentFrameGraph()
    g.add(edge(1, 2, 0, rng))
    g.add(edge(3, 2, 1, rng).flipped())  # edges come in either direction
    for me in (1, 2, 3):
        sol = g.solve(me)
        assert sol.root == 1 and sol.component == [1, 2, 3]
        check(sol, (1, 2, 3))


def test_an_agent_without_edges_stays_in_its_own_frame():
    rng = np.random.default_rng(1)
    g = AgentFrameGraph()
    g.add(edge(2, 3, 0, rng))
    sol = g.solve(4)
    assert sol.root == 4 and sol.component == [4]
    np.testing.assert_allclose(sol.T_to_global[4], np.eye(4))
    sol = g.solve(3)
    assert sol.root == 2 and sol.component == [2, 3]


def test_one_wrong_edge_between_a_pair_is_outvoted():
    rng = np.random.default_rng(2)
    g = AgentFrameGraph()
    good = [edge(1, 2, k, rng) for k in range(3)]
    bad = edge(1, 2, 9, rng, wrong=True, inliers=200)  # even with the most inliers
    for e in (*good, bad):
        g.add(e)
    sol = g.solve(2)
    assert sol.outliers == [bad.key()]
    check(sol, (1, 2), tol_m=0.01)


def test_one_wrong_edge_in_a_cycle_is_dropped():
    rng = np.random.default_rng(3)
    g = AgentFrameGraph()
    for k in range(2):
        g.add(edge(1, 2, k, rng))
        g.add(edge(2, 3, 10 + k, rng))
        g.add(edge(3, 4, 20 + k, rng))
    bad = edge(1, 4, 30, rng, wrong=True, inliers=30)
    g.add(bad)
    sol = g.solve(4)
    assert sol.root == 1 and sol.component == [1, 2, 3, 4]
    assert bad.key() in sol.outliers
    check(sol, (1, 2, 3, 4), tol_m=0.03)


def test_a_consistent_cycle_is_refined_jointly():
    rng = np.random.default_rng(4)
    g = AgentFrameGraph()
    for a, b in ((1, 2), (2, 3), (1, 3)):
        for k in range(3):
            g.add(edge(a, b, 10 * a + k, rng))
    sol = g.solve(3)
    assert sol.outliers == []
    check(sol, (1, 2, 3), tol_m=0.01, tol_deg=0.5)


def test_adding_the_same_edge_twice_is_idempotent():
    rng = np.random.default_rng(5)
    g = AgentFrameGraph()
    e = edge(1, 2, 0, rng)
    assert g.add(e) and not g.add(e) and not g.add(e.flipped())
    assert len(g.edges) == 1
