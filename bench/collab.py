"""Inter-agent loop closure benchmark: two real daemons, each in its own frame, on a synthetic pair.

    .venv/bin/python bench/collab.py [--frames 300] [--size 320x240] [--noise kinect]
        [--out runs/bench_collab] [--budget 250kB/s] [--set K=V ...] [--json OUT]

Synthesises a 2-agent room (`mcnd synth`), runs `mcnd launch --agents 2`
(tracking + mapping + loop channel; no GT pose enters a daemon), then scores
the run against the ground truth:

- loop precision / recall against GT covisibility (a keyframe pair truly
  overlaps when >= 5 % of one's depth points land on the other's surface,
  within 5 cm): for the descriptor's top-1 match of every keyframe
  ("descriptor match only": precision over all queries, recall over the
  queries that truly overlap something) and for the geometric check on the
  pairs the daemons asked for (precision over the accepted, recall over the
  checked pairs that truly overlap);
- the classical peer on the very same checked pairs: Open3D FPFH features +
  RANSAC on the two keyframes' full depth clouds, then point-to-plane ICP
  (accepted at ICP fitness >= 0.3 and inlier RMSE <= 1.5 cm);
- registration error of T(agent 2 -> agent 1) (cm, degrees) from the
  agents' frames.json;
- "+ geometric check" scores the edges as checked (frames.json T_ab_check:
  the RANSAC + ICP measurement moved by the latest keyframe poses, the
  agent-frame graph re-solved from them here); "+ consistency-loss
  refinement" scores the frames the agents ended with (T_ab: refined where
  the refinement was accepted, mcnd/collab/consistency.py; off by default:
  --set agent.loop_refine_rays=384 [--set agent.loop_refine_at=weights]). One run gives
  both: the rest of that run (distillation, later checks) saw the refined
  frames;
- global ATE RMSE (cm): both agents' global_traj.txt with ONE SE(3)
  alignment; the "single agents" row does the same with the own-frame
  traj.txt (what the agents have without registration);
- time to the first verified loop (s since the daemon started) and bytes on
  the wire by channel, and whether the weights channel was silent until the
  pair was verified.

- "+ stage two" scores global_traj.txt as the daemons wrote it: each agent's own
  keyframes bent to its edges with lower-id peers (mcnd/collab/stagetwo.py; on by
  default, off: --set agent.stage_two=false); the rows above it move each own
  trajectory rigidly by T own -> global.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from mcnd.collab.align import rigid_error  # noqa: E402
from mcnd.collab.descriptors import similarity_matrix  # noqa: E402
from mcnd.collab.frames import AgentFrameGraph, InterAgentEdge  # noqa: E402
from mcnd.data import open_sequence  # noqa: E402
from mcnd.eval.trajectory import Trajectory, global_ate, read_trajectory  # noqa: E402

MCND = [sys.executable, "-m", "cli.main"]
COVIS_MIN = 0.05


def covisibility(a, b, K: np.ndarray, step: int = 4) -> float:
    """Share of frame a's depth points (every step px) that land on frame b's surface (5 cm)."""
    h, w = a.depth.shape
    v, u = np.mgrid[0:h:step, 0:w:step]
    d = a.depth[::step, ::step]
    m = d > 0
    x = np.stack([(u - K[0, 2]) / K[0, 0] * d, (v - K[1, 2]) / K[1, 1] * d, d, np.ones_like(d)], -1)
    y = x[m] @ (np.linalg.inv(b.pose) @ a.pose).T
    z = y[:, 2]
    ok = z > 0.05
    uu = K[0, 0] * y[:, 0] / np.maximum(z, 1e-6) + K[0, 2]
    vv = K[1, 1] * y[:, 1] / np.maximum(z, 1e-6) + K[1, 2]
    ok &= (uu >= 0) & (uu < w - 1) & (vv >= 0) & (vv < h - 1)
    db = b.depth[np.clip(vv.astype(int), 0, h - 1), np.clip(uu.astype(int), 0, w - 1)]
    ok &= np.abs(db - z) < 0.05
    return float(ok.mean()) if len(ok) else 0.0


def kf_frames(run: Path, k: int, other: int) -> dict[int, int]:
    """Agent k's keyframe id -> frame index, as agent `other` received them."""
    rec = json.loads((run / f"agent{other}" / "peers" / f"agent{k}.json").read_text())
    return {int(kf): int(v[0]) for kf, v in rec["kf_frames"].items()}


def kf_descriptors(run: Path, k: int, other: int) -> tuple[np.ndarray, np.ndarray]:
    z = np.load(run / f"agent{other}" / "peers" / f"agent{k}_keyframes.npz")
    return z["kf_ids"], z["descriptors"]


def o3d_register(fa, fb, K: np.ndarray) -> tuple[np.ndarray, float, float, float]:
    """Open3D FPFH + RANSAC + point-to-plane ICP: T (b's camera -> a's), fitness, rmse, s."""
    import open3d as o3d

    def cloud(f):
        h, w = f.depth.shape
        intr = o3d.camera.PinholeCameraIntrinsic(w, h, K[0, 0], K[1, 1], K[0, 2], K[1, 2])
        dep = o3d.geometry.Image(np.ascontiguousarray(f.depth.astype(np.float32)))
        pc = o3d.geometry.PointCloud.create_from_depth_image(dep, intr, depth_scale=1.0)
        pc = pc.voxel_down_sample(0.03)
        pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=0.1, max_nn=30))
        fpfh = o3d.pipelines.registration.compute_fpfh_feature(
            pc, o3d.geometry.KDTreeSearchParamHybrid(radius=0.25, max_nn=100)
        )
        return pc, fpfh

    t0 = time.perf_counter()
    reg = o3d.pipelines.registration
    pa, ha = cloud(fa)
    pb, hb = cloud(fb)
    r = reg.registration_ransac_based_on_feature_matching(
        pb, pa, hb, ha, True, 0.05,
        reg.TransformationEstimationPointToPoint(False), 3,
        [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9),
         reg.CorrespondenceCheckerBasedOnDistance(0.05)],
        reg.RANSACConvergenceCriteria(20000, 0.999),
    )  # fmt: skip
    icp = reg.registration_icp(
        pb, pa, 0.03, r.transformation, reg.TransformationEstimationPointToPlane()
    )
    return np.asarray(icp.transformation), icp.fitness, icp.inlier_rmse, time.perf_counter() - t0


def checked_frames(doc: dict, me: int) -> dict[int, np.ndarray]:
    """T own -> global of every agent as `me` would solve it from the edges as checked
    (T_ab_check where frames.json has it), without the consistency-loss refinement."""
    g = AgentFrameGraph()
    for e in doc["edges"]:
        T = np.array(e.get("T_ab_check", e["T_ab"]))
        g.add(InterAgentEdge(e["a"], e["kf_a"], e["b"], e["kf_b"], T, e["inliers"], e["rmse_m"]))
    return g.solve(me).T_to_global


def offline_refine(run: Path, frames: dict, gt0: dict) -> tuple[dict, list]:
    """Refine each agent's own edges from T_ab_check on its final field and the peer's
    weights it holds (mcnd.collab.consistency, the daemon's defaults, 384 rays of the
    edge's own keyframe); returns {agent: T own -> global from the refined edges} and a
    row per edge (agent, key, error before cm / deg, after cm / deg, accepted)."""
    import torch

    from mcnd.agent.checkpoint import load_checkpoint
    from mcnd.collab.consistency import refine_registration
    from mcnd.config import load_config
    from mcnd.field.hybrid import SubmapChain
    from mcnd.render.rays import pixel_rays
    from mcnd.render.renderer import make_renderer

    sols, out = {}, []
    for k, doc in frames.items():
        d = run / f"agent{k}"
        state, kf, versions = load_checkpoint(d / "checkpoint")
        cfg = load_config(path=d / "config.toml")
        chains = {}
        ends = {x for e in doc["edges"] if k in (e["a"], e["b"]) for x in (e["a"], e["b"])}
        for who, st in ((k, state),) + tuple(
            (p, {n[2:]: v for n, v in np.load(d / "peers" / f"agent{p}_weights.npz").items()})
            for p in sorted(ends - {k})
        ):
            c = SubmapChain(cfg.field)
            c.load_state({n: v for n, v in st.items() if n.startswith("submap")})
            c.eval().requires_grad_(False)
            chains[who] = c
        ren = make_renderer(cfg.render, cfg.mapping.truncation_m)
        with torch.no_grad():
            ren.log_beta.fill_(float(np.asarray(state["renderer.log_beta"]).ravel()[0]))
        w, h, fx, fy, cx, cy = versions["intrinsics"]
        Kt = torch.tensor([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]], dtype=torch.float32)
        ids = [int(i) for i in kf["ids"]]
        g = AgentFrameGraph()
        for e in doc["edges"]:
            T_ab = np.array(e.get("T_ab_check", e["T_ab"]))
            if k in (e["a"], e["b"]) and (e["kf_a"] if k == e["a"] else e["kf_b"]) in ids:
                mine, peer = (e["kf_a"], e["b"]) if k == e["a"] else (e["kf_b"], e["a"])
                T = T_ab if k == e["a"] else np.linalg.inv(T_ab)
                s = ids.index(mine)
                o, dirs = pixel_rays(
                    torch.tensor(kf["uv"], dtype=torch.float32), Kt,
                    torch.tensor(kf["poses"][s], dtype=torch.float32),
                )  # fmt: skip
                dep = torch.tensor(kf["depth"][s], dtype=torch.float32)
                pick = torch.randint(0, len(o), (384,), generator=torch.Generator().manual_seed(0))

                def q(c):
                    return lambda pts, with_color=True, color_mask=None: c.query(
                        pts, None, with_color, color_mask
                    )

                res = refine_registration(
                    q(chains[k]), q(chains[peer]), T, o[pick], dirs[pick], dep[pick], ren,
                    cfg.mapping.truncation_m,
                )  # fmt: skip
                T_gt = np.linalg.inv(gt0[k]) @ gt0[peer]
                e0, e1 = rigid_error(T, T_gt), rigid_error(res.T_ab, T_gt)
                out.append((k, (e["a"], e["kf_a"], e["b"], e["kf_b"]), e0, e1, res.accepted))
                T_ab = res.T_ab if k == e["a"] else np.linalg.inv(res.T_ab)
            g.add(InterAgentEdge(e["a"], e["kf_a"], e["b"], e["kf_b"], T_ab, e["inliers"],
                                 e["rmse_m"]))  # fmt: skip
        sols[k] = g.solve(k).T_to_global
    return sols, out


def prec_rec(tp: int, n_pos_pred: int, n_true: int) -> tuple[float | None, float | None]:
    return (tp / n_pos_pred if n_pos_pred else None, tp / n_true if n_true else None)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--size", default="320x240")
    ap.add_argument("--noise", default="kinect")
    ap.add_argument("--out", type=Path, default=ROOT / "runs" / "bench_collab")
    ap.add_argument("--budget", default="250kB/s")
    ap.add_argument("--set", dest="sets", action="append", default=[])
    ap.add_argument("--reuse", action="store_true", help="score an existing run in --out")
    ap.add_argument("--json", type=Path)
    ap.add_argument(
        "--offline-refine",
        action="store_true",
        help="also refine every edge on the agents' final fields (checkpoints and the peers'"
        " weights they hold), from the checked T, and score that",
    )
    a = ap.parse_args()
    out: Path = a.out
    scene, run = out / "scene", out / "swarm"
    if not a.reuse:
        subprocess.run(["rm", "-rf", str(out)], check=True)
        out.mkdir(parents=True)
        subprocess.run(
            MCND + ["synth", str(scene), "--agents", "2", "--frames", str(a.frames),
                    "--size", a.size, "--noise", a.noise, "--seed", "0"],
            cwd=ROOT, check=True, stdout=subprocess.DEVNULL,
        )  # fmt: skip
        t0 = time.perf_counter()
        cmd = MCND + ["launch", "--agents", "2", "--data", str(scene), "--out", str(run)]
        cmd += ["--budget", a.budget, "--linger", "10"] + sum((["--set", s] for s in a.sets), [])
        with open(out / "launch.log", "w") as log:
            rc = subprocess.run(cmd, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT).returncode
        print(
            f"launch: exit {rc} after {time.perf_counter() - t0:.0f} s (log {out / 'launch.log'})"
        )
    seqs = {k: open_sequence(scene / f"agent{k}") for k in (1, 2)}
    K = seqs[1].intrinsics.K
    frames = {k: json.loads((run / f"agent{k}" / "frames.json").read_text()) for k in (1, 2)}
    kfmap = {1: kf_frames(run, 1, 2), 2: kf_frames(run, 2, 1)}
    cache: dict = {}

    def frame(k, i):
        if (k, i) not in cache:
            cache[(k, i)] = seqs[k].frame(i)
        return cache[(k, i)]

    def true_overlap(ka, kfa, kb, kfb) -> float:
        fa, fb = frame(ka, kfmap[ka][kfa]), frame(kb, kfmap[kb][kfb])
        return max(covisibility(fa, fb, K), covisibility(fb, fa, K))

    rows = []
    # ---- descriptor match only: top-1 of every keyframe of each agent among the other's
    tp = n_q = n_true_q = 0
    for ka, kb in ((1, 2), (2, 1)):
        ida, da = kf_descriptors(run, ka, kb)
        idb, db = kf_descriptors(run, kb, ka)
        S = similarity_matrix(da, db)
        for r, kfa in enumerate(ida.tolist()):
            best = int(idb[int(np.argmax(S[r]))])
            fa = frame(ka, kfmap[ka][kfa])
            any_true = any(
                covisibility(fa, frame(kb, kfmap[kb][int(j)]), K) >= COVIS_MIN for j in idb.tolist()
            )
            n_q += 1
            n_true_q += any_true
            tp += any_true and true_overlap(ka, kfa, kb, best) >= COVIS_MIN
    p, r = tp / n_q if n_q else None, tp / n_true_q if n_true_q else None
    rows.append(("descriptor match only (top-1)", p, r, None, None, None, f"{n_q} queries"))
    # ---- geometric check on the checked pairs (both agents' checks)
    checked = [(k, c) for k in (1, 2) for c in frames[k]["checks"]]
    g_true = [true_overlap(k, c["my_kf"], c["peer"], c["peer_kf"]) >= COVIS_MIN for k, c in checked]
    acc = [c["accepted"] for _, c in checked]
    # an accepted edge is right when its camera-to-camera motion matches the GT
    false_acc = 0
    for (k, c), ok in zip(checked, acc, strict=True):
        if not ok:
            continue
        e = next(
            (e for e in frames[k]["edges"] if {(e["a"], e["kf_a"]), (e["b"], e["kf_b"])}
             == {(k, c["my_kf"]), (c["peer"], c["peer_kf"])}), None,
        )  # fmt: skip
        T = np.array(e.get("T_ab_check", e["T_ab"]))  # b's frame -> a's frame, as checked
        g0a, g0b = frame(e["a"], 0).pose, frame(e["b"], 0).pose
        dt, dr = rigid_error(T, np.linalg.inv(g0a) @ g0b)
        false_acc += dt > 0.05 or dr > 3.0
    tp_g = sum(a_ and t for a_, t in zip(acc, g_true, strict=True))
    p, r = prec_rec(tp_g, sum(acc), sum(g_true))
    T21 = np.array(frames[1]["T_to_global_all"].get("2", np.eye(4).tolist()))
    gt21 = np.linalg.inv(frame(1, 0).pose) @ frame(2, 0).pose
    dt_ref, dr_ref = rigid_error(T21, gt21)
    registered = frames[1]["component"] == [1, 2]
    bent = [read_trajectory(run / f"agent{k}" / "global_traj.txt") for k in (1, 2)]
    gts = [read_trajectory(scene / f"agent{k}" / "traj.txt") for k in (1, 2)]
    own = [read_trajectory(run / f"agent{k}" / "traj.txt") for k in (1, 2)]
    rigid = [
        Trajectory(
            np.array(frames[k]["T_to_global"])[None] @ own[k - 1].poses, own[k - 1].timestamps
        )
        for k in (1, 2)
    ]  # stage one: the frames the agents ended with, each trajectory moved rigidly
    g_ate_ref = global_ate(rigid, gts)[0].rmse_cm
    chk = {k: checked_frames(frames[k], k) for k in (1, 2)}
    dt, dr = rigid_error(chk[1].get(2, np.eye(4)), gt21)
    g_ate = global_ate(
        [Trajectory(chk[k].get(k, np.eye(4))[None] @ own[k - 1].poses, own[k - 1].timestamps)
         for k in (1, 2)], gts,
    )[0].rmse_cm  # fmt: skip
    refs = [(k, e["refinement"]) for k in (1, 2) for e in frames[k]["edges"] if "refinement" in e]
    own_ate = global_ate(own, gts)[0].rmse_cm
    each = [global_ate([own[i]], [gts[i]])[0].rmse_cm for i in (0, 1)]
    first = [frames[k]["counts"]["first_accept_s"] for k in (1, 2)]
    first = min([f for f in first if f is not None], default=None)
    rows.insert(
        0,
        ("single agents, own frames", None, None, None, None, own_ate,
         f"own ATE {each[0]:.2f} / {each[1]:.2f} cm"),
    )  # fmt: skip
    rows.append(
        ("+ geometric check (SIFT 3-D RANSAC + ICP)", p, r,
         dt * 100 if registered else None, dr if registered else None,
         g_ate if registered else None,
         f"{len(checked)} checks, {sum(acc)} accepted, {false_acc} false, first at {first} s"),
    )  # fmt: skip
    # ---- the classical peer on the same pairs
    o3_ok = o3_tp = 0
    o3_s = []
    o3_err = []
    for (k, c), t in zip(checked, g_true, strict=True):
        fa, fb = frame(k, kfmap[k][c["my_kf"]]), frame(c["peer"], kfmap[c["peer"]][c["peer_kf"]])
        T, fit, rmse, sec = o3d_register(fa, fb, K)
        o3_s.append(sec)
        ok = fit >= 0.3 and rmse <= 0.015
        o3_ok += ok
        e = rigid_error(T, np.linalg.inv(fa.pose) @ fb.pose)
        if ok:
            o3_tp += t and e[0] <= 0.05 and e[1] <= 3
            o3_err.append(e)
    p, r = prec_rec(o3_tp, o3_ok, sum(g_true))
    med = np.median(np.array(o3_err), axis=0) if o3_err else (None, None)
    rows.append(
        ("peer: Open3D FPFH+RANSAC+ICP, same pairs", p, r,
         med[0] * 100 if med[0] is not None else None, med[1], None,
         f"{o3_ok} accepted; {np.mean(o3_s) * 1e3:.0f} ms/pair (per-pair error, median)"),
    )  # fmt: skip
    n_acc = sum(r["refined"] for _, r in refs)
    why: dict[str, int] = {}
    for _, r in refs:
        if not r["refined"]:
            why[r["reason"]] = why.get(r["reason"], 0) + 1
    moved = [r["delta_cm"] for _, r in refs if r["refined"]]
    rows.append(
        ("+ consistency-loss refinement", None, None,
         dt_ref * 100 if registered else None, dr_ref if registered else None,
         g_ate_ref if registered else None,
         f"{len(refs)} edge refinements (both agents), {n_acc} accepted"
         + (f" (moved {min(moved):.2f}-{max(moved):.2f} cm)" if moved else "")
         + (f", kept: {why}" if why else "")
         + (f", {np.mean([r['seconds'] for _, r in refs]):.1f} s each" if refs else "")),
    )  # fmt: skip
    if a.offline_refine:
        sols, per_edge = offline_refine(run, frames, {k: frame(k, 0).pose for k in (1, 2)})
        dt_o, dr_o = rigid_error(sols[1].get(2, np.eye(4)), gt21)
        g_ate_o = global_ate(
            [Trajectory(sols[k].get(k, np.eye(4))[None] @ own[k - 1].poses,
                        own[k - 1].timestamps) for k in (1, 2)], gts,
        )[0].rmse_cm  # fmt: skip
        acc_o = [x for x in per_edge if x[4]]
        rows.append(
            ("  refinement on the final fields (offline)", None, None,
             dt_o * 100 if registered else None, dr_o if registered else None,
             g_ate_o if registered else None,
             f"{len(per_edge)} edge copies, {len(acc_o)} accepted; per copy cm before -> after: "
             + ", ".join(f"{x[2][0] * 100:.2f}->{x[3][0] * 100:.2f}" for x in per_edge)),
        )  # fmt: skip
    s2 = {k: frames[k].get("stage_two") for k in (1, 2)}
    rows.append(
        ("+ stage two (global_traj.txt)", None, None, None, None,
         global_ate(bent, gts)[0].rmse_cm if registered else None,
         "; ".join(
             f"agent {k}: " + (f"{d['anchors']} anchors, {d['anchor_before_m'] * 100:.2f} -> "
                               f"{d['anchor_after_m'] * 100:.2f} cm, moved <= "
                               f"{d['moved_max_m'] * 100:.2f} cm" if d else "off")
             for k, d in s2.items()
         )),
    )  # fmt: skip

    def f(x, fmt="{:.3f}"):
        return "-" if x is None else fmt.format(x)

    print(f"\n2 agents x {a.frames} frames, {a.size}, noise {a.noise}; budget {a.budget} a link")
    print(
        f"{'row':44s} {'prec':>6s} {'recall':>6s} {'reg cm':>7s} {'reg deg':>7s} {'gATE cm':>8s}  notes"
    )
    for name, p_, r_, dcm, ddeg, ate_, note in rows:
        print(f"{name:44s} {f(p_, '{:.2f}'):>6s} {f(r_, '{:.2f}'):>6s} {f(dcm, '{:.2f}'):>7s} "
              f"{f(ddeg, '{:.2f}'):>7s} {f(ate_, '{:.2f}'):>8s}  {note}")  # fmt: skip
    print("\nbytes on the wire by channel (sender side), and the weights channel before the loop")
    chans = ("control", "desc", "pose", "loop", "weights")
    print(f"{'link':8s} " + " ".join(f"{c:>10s}" for c in chans) + "  weights before verified")
    traffic = {}
    for ka, kb in ((1, 2), (2, 1)):
        l = json.loads((run / f"agent{ka}" / "links.json").read_text())["links"][str(kb)]
        by = {c: l["channels"].get(c, {}).get("sent_bytes", 0) for c in chans}
        rec = json.loads((run / f"agent{kb}" / "peers" / f"agent{ka}.json").read_text())
        ver = frames[kb]["counts"]["verified_s"].get(str(ka))
        silent = rec["first_weights_s"] is None or (
            ver is not None and rec["first_weights_s"] >= ver
        )
        traffic[f"{ka}->{kb}"] = {**by, "weights_silent_before_loop": bool(silent)}
        print(f"{ka} -> {kb}   " + " ".join(f"{by[c]:>10d}" for c in chans)
              + f"  {'silent' if silent else 'NOT silent'}")  # fmt: skip
    if a.json:
        a.json.write_text(
            json.dumps(
                {"rows": rows, "traffic": traffic, "refinements": refs}, indent=1, default=str
            )
        )


if __name__ == "__main__":
    main()
