"""Precision of the inter-agent geometric check (registration of one keyframe pair), on
overlapping keyframe pairs of two agents whose ground-truth camera motion is known.

    .venv/bin/python bench/checks.py [--pairs 40] [--negatives 30] [--frames 80]
                                     [--work /tmp/mcnd_bench_checks] [--scene DIR ...] [--json OUT]

Scenes: a sweep of `mcnd synth` 2-agent scenes (generated once into --work: room size,
noise, texture, image size; overlap 0.5 so that pairs exist), or --scene folders of any
2-agent synthetic scene (agent1/, agent2/ with GT poses). Pairs: keyframes (every other
frame) of agent 1 and agent 2 whose GT cameras are within 0.4 m and 40 degrees, drawn
with a fixed seed. Negatives: keyframe pairs of the same two agents that share nothing
under GT (under 1 % of the peer's depth pixels, every 4th, land within 5 cm of the own
depth), drawn with the same seed; every method is run on them too and a negative it
accepts is a false accept (the room's walls, floor and materials repeat, so these are
the hard case of a geometric check). Rows per scene:
- `mcnd check`: what the daemons do: the own keyframe's features (extract_features), the
  peer's as they travel (to_packet -> from_packet: int16 mm, int8 normals), verify_pair
  (SIFT matches, RANSAC, point-to-plane ICP onto the own dense target);
- `mcnd check, 300-pt features`: the features before the dense own target (300 cloud
  points, normals from one pixel either side, ICP onto the own 300 points);
- `Open3D coloured ICP, full clouds`: the classical peer, with MORE data than travels
  (both frames' full depth and colour): Open3D's coloured ICP (Park et al. 2017,
  registration_colored_icp) at voxels of 4, 2 and 1 cm, from the same SIFT RANSAC start
  as mcnd's check; accepted when the last ICP fitness is >= 0.3. (Tried on the demo scene,
  10 pairs: FPFH RANSAC as the start, registration_ransac_based_on_feature_matching,
  165 cm median error on its walls and boxes, 11 s CPU a pair; plain point-to-plane ICP
  of the full clouds from this start slides along the walls, 6.3 cm / 0.02 deg.)
Columns: accepted / pairs, false accepts / negatives, translation error (cm) median / mean / p90 and rotation error
(deg) median of the accepted ones against the GT camera motion, the check packet's
encoded bytes (what the peer sends; Open3D's row would need both clouds), CPU ms a check.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

SWEEP = [  # name, mcnd synth arguments
    ("room 5x4, kinect, texture 1, 320x240", ["--room", "5x4", "--noise", "kinect"]),
    ("room 8x6, kinect, texture 1, 320x240", ["--room", "8x6", "--noise", "kinect"]),
    ("room 5x4, strong noise, 320x240", ["--room", "5x4", "--noise", "strong", "--seed", "1"]),
    ("room 5x4, kinect, texture 0.3, 320x240", ["--room", "5x4", "--noise", "kinect",
                                                "--texture", "0.3", "--seed", "2"]),
    ("room 5x4, kinect, 160x120", ["--room", "5x4", "--noise", "kinect", "--size", "160x120",
                                   "--seed", "3"]),
]  # fmt: skip


@dataclass
class Row:
    scene: str
    method: str
    pairs: int
    accepted: int
    err_cm_median: float
    err_cm_mean: float
    err_cm_p90: float
    err_deg_median: float
    packet_bytes: float
    cpu_ms: float
    negatives: int = 0
    false_accepts: int = 0


def synth(work: Path, name: str, args: list[str], frames: int) -> Path:
    """A 2-agent scene of the sweep (cached in work/)."""
    out = work / name.replace(" ", "_").replace(",", "")
    if not (out / "agent2" / "traj.txt").exists():
        cmd = [str(ROOT / ".venv/bin/mcnd"), "synth", str(out), "--agents", "2", "--frames",
               str(frames), "--overlap", "0.5", *args]  # fmt: skip
        subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    return out


def overlapping_pairs(s1, s2, n: int, seed: int) -> list[tuple[int, int]]:
    """n (i, j) frame pairs of agents 1 and 2 whose GT cameras are within 0.4 m and 40 deg."""
    P1 = {i: s1.frame(i).pose for i in range(0, len(s1), 2)}
    P2 = {j: s2.frame(j).pose for j in range(0, len(s2), 2)}
    pairs = []
    for i, a in P1.items():
        for j, b in P2.items():
            cos = np.clip(a[:3, 2] @ b[:3, 2], -1, 1)
            if np.linalg.norm(a[:3, 3] - b[:3, 3]) < 0.4 and np.degrees(np.arccos(cos)) < 40:
                pairs.append((i, j))
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(pairs), min(n, len(pairs)), replace=False) if pairs else []
    return [pairs[k] for k in pick]


def gt_overlap(fa, fb, intr, step: int = 4, tol_m: float = 0.05) -> float:
    """Share of frame b's valid depth pixels (every step-th) that frame a sees within tol_m
    under the GT poses (projected into a's image, compared with a's depth)."""
    K = intr.K
    v, u = np.mgrid[0 : fb.depth.shape[0] : step, 0 : fb.depth.shape[1] : step]
    z = fb.depth[v, u]
    ok = z > 0
    u, v, z = u[ok], v[ok], z[ok].astype(np.float64)
    p = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], 1)
    T = np.linalg.inv(fa.pose) @ fb.pose
    q = p @ T[:3, :3].T + T[:3, 3]
    zq = np.maximum(q[:, 2], 1e-6)
    uu = np.rint(q[:, 0] / zq * K[0, 0] + K[0, 2]).astype(int)
    vv = np.rint(q[:, 1] / zq * K[1, 1] + K[1, 2]).astype(int)
    h, w = fa.depth.shape
    ins = (q[:, 2] > 0.05) & (uu >= 0) & (vv >= 0) & (uu < w) & (vv < h)
    da = np.zeros(len(q))
    da[ins] = fa.depth[vv[ins], uu[ins]]
    seen = ins & (da > 0) & (np.abs(da - q[:, 2]) < tol_m)
    return float(seen.sum() / max(len(q), 1))


def non_overlapping_pairs(s1, s2, n: int, seed: int) -> list[tuple[int, int]]:
    """n (i, j) keyframe pairs of agents 1 and 2 that share nothing under GT (gt_overlap
    under 1 %)."""
    F1 = {i: s1.frame(i) for i in range(0, len(s1), 2)}
    F2 = {j: s2.frame(j) for j in range(0, len(s2), 2)}
    pairs = [
        (i, j)
        for i, a in F1.items()
        for j, b in F2.items()
        if gt_overlap(a, b, s1.intrinsics) < 0.01
    ]
    rng = np.random.default_rng(seed + 1)
    pick = rng.choice(len(pairs), min(n, len(pairs)), replace=False) if pairs else []
    return [pairs[k] for k in pick]


def _score(scene: str, method: str, errs: list, n: int, nbytes: list, cpu_s: float) -> Row:
    e = np.array(errs) if errs else np.full((1, 2), np.nan)
    return Row(
        scene, method, n, len(errs), float(np.median(e[:, 0])), float(e[:, 0].mean()),
        float(np.percentile(e[:, 0], 90)), float(np.median(e[:, 1])),
        float(np.mean(nbytes)) if nbytes else float("nan"), 1000 * cpu_s / max(n, 1),
    )  # fmt: skip


def mcnd_rows(name: str, s1, s2, pairs, variants: dict[str, dict], negs=()) -> list[Row]:
    from mcnd.collab.align import rigid_error
    from mcnd.collab.checkpacket import (
        CheckThresholds,
        extract_features,
        from_packet,
        to_packet,
        verify_pair,
    )
    from protocol.codec import encode

    def check(i: int, j: int, kw: dict, nbytes: list):
        f1, f2 = s1.frame(i), s2.frame(j)
        mine = extract_features(f1.rgb, f1.depth, s1.intrinsics, **kw)
        theirs = extract_features(f2.rgb, f2.depth, s2.intrinsics, **kw)
        pkt = to_packet(theirs, request_id=1, kf_id=j, intrinsics=s2.intrinsics, pose=f2.pose)
        nbytes.append(len(encode(pkt, 2, 1)))
        out = verify_pair(mine, from_packet(pkt), CheckThresholds(), np.random.default_rng(i))
        return out, np.linalg.inv(f1.pose) @ f2.pose

    rows = []
    for method, kw in variants.items():
        errs, nbytes = [], []
        t0 = time.process_time()
        for i, j in pairs:
            out, T_gt = check(i, j, kw, nbytes)
            if out.accepted:
                dt, dr = rigid_error(out.T_ab, T_gt)
                errs.append((dt * 100, dr))
        row = _score(name, method, errs, len(pairs), nbytes, time.process_time() - t0)
        row.negatives = len(negs)
        row.false_accepts = sum(check(i, j, kw, [])[0].accepted for i, j in negs)
        rows.append(row)
    return rows


def open3d_row(name: str, s1, s2, pairs, voxels=(0.04, 0.02, 0.01), negs=()) -> Row:
    """Open3D multi-scale coloured ICP of the peer's full coloured cloud onto the own one
    (voxels of 4, 2, 1 cm, gate 1.5 voxels) from the same SIFT RANSAC start as mcnd's check."""
    from mcnd.collab.align import ransac_rigid, rigid_error
    from mcnd.collab.checkpacket import CheckThresholds, extract_features, match_features
    from mcnd.o3d import skip_open3d_ml

    skip_open3d_ml()
    import open3d as o3d

    reg = o3d.pipelines.registration
    thr = CheckThresholds()

    def clouds(f, intr):
        v, u = np.nonzero(f.depth > 0)
        z = f.depth[v, u].astype(np.float64)
        p = np.stack([(u - intr.cx) / intr.fx * z, (v - intr.cy) / intr.fy * z, z], 1)
        full = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p))
        full.colors = o3d.utility.Vector3dVector(f.rgb[v, u].astype(np.float64) / 255)
        out = []
        for vox in voxels:
            pc = full.voxel_down_sample(vox)
            pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * vox, max_nn=30))
            pc.orient_normals_towards_camera_location(np.zeros(3))
            out.append(pc)
        return out

    def register(i: int, j: int):
        """(T_ab, T_gt) when accepted, else None."""
        f1, f2 = s1.frame(i), s2.frame(j)
        fa = extract_features(f1.rgb, f1.depth, s1.intrinsics, target_points=0)
        fb = extract_features(f2.rgb, f2.depth, s2.intrinsics, target_points=0)
        m = match_features(fa.features, fb.features)
        if len(m) < thr.min_inliers:
            return None
        r = ransac_rigid(fb.points[m[:, 1]].astype(np.float64),
                         fa.points[m[:, 0]].astype(np.float64), thr.ransac_m,
                         np.random.default_rng(i))  # fmt: skip
        if r is None or r.n_inliers < thr.min_inliers:
            return None
        T = r.T
        for a, b, vox in zip(
            clouds(f1, s1.intrinsics), clouds(f2, s2.intrinsics), voxels, strict=True
        ):
            icp = reg.registration_colored_icp(
                b, a, 1.5 * vox, T, reg.TransformationEstimationForColoredICP(),
                reg.ICPConvergenceCriteria(1e-6, 1e-6, 30),
            )  # fmt: skip
            T = np.asarray(icp.transformation)
        return (T, np.linalg.inv(f1.pose) @ f2.pose) if icp.fitness >= 0.3 else None

    errs = []
    t0 = time.process_time()
    for i, j in pairs:
        got = register(i, j)
        if got is not None:
            dt, dr = rigid_error(*got)
            errs.append((dt * 100, dr))
    row = _score(name, "Open3D coloured ICP, full clouds", errs, len(pairs), [],
                 time.process_time() - t0)  # fmt: skip
    row.negatives = len(negs)
    row.false_accepts = sum(register(i, j) is not None for i, j in negs)
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--pairs", type=int, default=40, help="keyframe pairs a scene")
    ap.add_argument("--negatives", type=int, default=30, help="non-overlapping pairs a scene")
    ap.add_argument("--frames", type=int, default=80, help="frames an agent (sweep scenes)")
    ap.add_argument("--seed", type=int, default=0, help="of the pair draw")
    ap.add_argument("--work", type=Path, default=Path("/tmp/mcnd_bench_checks"))
    ap.add_argument("--scene", type=Path, action="append", default=[], help="instead of the sweep")
    ap.add_argument("--no-open3d", action="store_true", help="skip the Open3D row")
    ap.add_argument("--json", type=Path, help="write the rows here")
    a = ap.parse_args()
    from mcnd.data import open_sequence

    scenes = [(str(p), p) for p in a.scene] or [
        (name, synth(a.work, name, args, a.frames)) for name, args in SWEEP
    ]
    variants = {
        "mcnd check": {},
        "mcnd check, 300-pt features": dict(cloud_points=300, target_points=0, normal_px=1),
    }
    rows: list[Row] = []
    for name, path in scenes:
        s1, s2 = open_sequence(path / "agent1"), open_sequence(path / "agent2")
        pairs = overlapping_pairs(s1, s2, a.pairs, a.seed)
        if not pairs:
            print(f"{name}: no overlapping pairs", flush=True)
            continue
        negs = non_overlapping_pairs(s1, s2, a.negatives, a.seed) if a.negatives else []
        new = mcnd_rows(name, s1, s2, pairs, variants, negs)
        if not a.no_open3d:
            new.append(open3d_row(name, s1, s2, pairs, negs=negs))
        for r in new:
            print(f"{r.scene} | {r.method}: {r.accepted}/{r.pairs}, {r.err_cm_median:.3f} cm, "
                  f"false accepts {r.false_accepts}/{r.negatives}", flush=True)  # fmt: skip
        rows += new
    head = ("| scene | method | accepted | false accepts | err cm median / mean / p90 "
            "| err deg median | packet kB | CPU ms a check | vs Open3D (median cm) |")  # fmt: skip
    print("\n" + head + "\n|" + "---|" * 9)
    peer = {r.scene: r.err_cm_median for r in rows if r.method.startswith("Open3D")}
    for r in rows:
        ratio = r.err_cm_median / peer[r.scene] if r.scene in peer else float("nan")
        kb = f"{r.packet_bytes / 1000:.1f}" if np.isfinite(r.packet_bytes) else "-"
        print(f"| {r.scene} | {r.method} | {r.accepted}/{r.pairs} | "
              f"{r.false_accepts}/{r.negatives} | {r.err_cm_median:.3f} / "
              f"{r.err_cm_mean:.3f} / {r.err_cm_p90:.3f} | {r.err_deg_median:.3f} | {kb} | "
              f"{r.cpu_ms:.0f} | {ratio:.2f}x |")  # fmt: skip
    if a.json:
        a.json.write_text(json.dumps([asdict(r) for r in rows], indent=1))


if __name__ == "__main__":
    main()
