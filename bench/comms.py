"""Communication benchmark: bytes per keyframe by channel, and weight exchange for one map.

    .venv/bin/python bench/comms.py [--preset cpu] [--rounds 20] [--iters 10] [--json OUT]

Part 1 encodes the messages one keyframe costs (real descriptors of a
rendered synthetic frame, or of a procedural texture when mcnd.data.synth
is missing; SIFT check features of mcnd.collab.checkpacket for the check packet) with protocol.codec and
reports their sizes on the wire (payload bytes; the transport adds its own
per-message overhead).

Part 2 takes a real field (mcnd.field SubmapChain of the preset;
randomly initialised arrays of the same shapes if mcnd.field is missing),
lets a mapper-like optimiser (Adam, lr from the preset) fit an analytic
room region by region, one region per round, and after every round syncs
a peer three ways: a full fp32 snapshot each round, and DeltaEncoder
deltas: int8, fp16, int8 skipping rows that moved at most 1e-4 in the
round, int8 after a float16 (not float32) first snapshot, and the daemon's
scheme (int8 rows that moved more than fusion.send_min_change after a
coarse first snapshot, fusion.send_full_step; the overlap focus needs a
peer and is not modelled here).
Reported after rounds 1, 5 and 20: cumulative MB on the wire (including
the initial snapshot the peer needs in every scheme) and the peer's
relative error ||held - sender|| / ||sender||.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mcnd.collab.descriptors import default_model, procedural_textures  # noqa: E402
from mcnd.config import make_config  # noqa: E402
from protocol import decode, encode  # noqa: E402
from protocol.deltas import DeltaEncoder, apply, full_snapshot, relative_error  # noqa: E402
from protocol.messages import (  # noqa: E402
    AlignmentResult,
    Hello,
    KeyframeDescriptors,
    LoopRequest,
    PoseUpdates,
    pose_to_vec7,
)

MB = 1e6
PAPER = "MCN-SLAM paper, Replica 2 agents: 0.21 MB descriptors, 0.34 MB poses, 24.73 MB weights"


# ---------------------------------------------------------------- part 1: per keyframe


def _frame() -> tuple[np.ndarray, np.ndarray, np.ndarray, str]:
    """An RGB-D frame (rgb, depth, K) to describe: rendered if mcnd.data.synth exists."""
    try:
        from mcnd.data import synth

        spec = synth.SynthSpec(scene="room", width=320, height=240, seed=0)
        scene = synth.build_scene(spec)
        pos, yaw, pitch = scene.tour.at(np.array([0.0]))
        rgb, depth = synth.render(
            scene, spec.intrinsics(), synth.look_pose(pos[0], yaw[0], pitch[0])
        )
        return rgb, depth, spec.intrinsics().K, "synthetic room frame 320x240"
    except ImportError:
        rgb = procedural_textures(1, seed=7, height=240, width=320)[0]
        K = np.array([[230.0, 0, 159.5], [0, 230.0, 119.5], [0, 0, 1]])
        return rgb, np.full(rgb.shape[:2], 2.0, np.float32), K, "procedural texture 320x240"


def _poses(n: int, rng: np.random.Generator) -> np.ndarray:
    T = np.tile(np.eye(4), (n, 1, 1))
    for i in range(n):
        q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        T[i, :3, :3] = q * np.sign(np.linalg.det(q))
        T[i, :3, 3] = rng.uniform(-3, 3, 3)
    return T


def keyframe_bytes() -> tuple[list[tuple[str, str, int, float]], str]:
    """Rows (channel, message, frame bytes, bytes per keyframe)."""

    rng = np.random.default_rng(0)
    rgb, depth, K, what = _frame()
    model = default_model()
    d = model.describe(rgb)
    rows: list[tuple[str, str, int, float]] = []

    def kf_desc(n: int, vec7: bool) -> int:
        T = _poses(n, rng)
        msg = KeyframeDescriptors(
            kf_ids=np.arange(n, dtype=np.int64),
            frame_indices=np.arange(n, dtype=np.int64) * 7,
            timestamps=np.arange(n) / 30.0,
            descriptors=np.tile(d, (n, 1)) if n == 1 else _descs(n, rng, d),
            poses=pose_to_vec7(T).astype(np.float32) if vec7 else T,
            method=model.name,
        )
        return len(encode(msg, 1, 1))

    for n, vec7 in ((1, False), (1, True), (10, True)):
        b = kf_desc(n, vec7)
        pose = "7 x f32" if vec7 else "4x4 f64"
        rows.append(("desc", f"kf_desc, batch {n}, pose {pose}", b, b / n))
    for window, vec7 in ((8, False), (8, True)):
        T = _poses(window, rng)
        msg = PoseUpdates(
            version=3,
            kf_ids=np.arange(window, dtype=np.int64),
            poses=pose_to_vec7(T).astype(np.float32) if vec7 else T,
        )
        b = len(encode(msg, 1, 1))
        pose = "7 x f32" if vec7 else "4x4 f64"
        rows.append(("pose", f"pose_upd, window of {window} KFs, {pose}", b, float(b)))
    # loop: one check of one keyframe pair (not every keyframe pays this), with the
    # check features the daemons send (mcnd.collab.checkpacket)
    from mcnd.collab.checkpacket import extract_features, to_packet
    from mcnd.types import Intrinsics

    intr = Intrinsics(rgb.shape[1], rgb.shape[0], K[0, 0], K[1, 1], K[0, 2], K[1, 2])
    feats = extract_features(rgb, depth, intr)
    pkt = to_packet(feats, request_id=1, kf_id=12, intrinsics=intr, pose=_poses(1, rng)[0])
    msgs = [
        ("loop_req", LoopRequest(request_id=1, query_kf=40, target_kf=12, score=0.71)),
        (
            f"check_pkt, {len(pkt.points)} SIFT keypoints + {len(pkt.cloud)} cloud points",
            pkt,
        ),
        (
            "align_res",
            AlignmentResult(
                request_id=1,
                src_kf=40,
                dst_kf=12,
                transform=_poses(1, rng)[0],
                matches=60,
                inliers=30,
                rmse_m=0.006,
                icp_rmse_m=0.001,
                icp_fitness=0.2,
                accepted=True,
            ),
        ),  # fmt: skip
    ]
    for name, m in msgs:
        b = len(encode(m, 1, 1))
        rows.append(("loop", name, b, float("nan")))
    b = len(encode(Hello(agent=1, swarm="default", host="robot1", pid=1234, preset="cpu"), 1, 1))
    rows.append(("control", "hello (once per peer)", b, float("nan")))
    return rows, f"{what}; descriptor {model.name}, {d.nbytes} B"


def _descs(n: int, rng: np.random.Generator, d: np.ndarray) -> np.ndarray:
    """n distinct real descriptors (of n procedural textures)."""
    model = default_model()
    imgs = procedural_textures(n, seed=int(rng.integers(1 << 30)), height=120, width=160)
    return np.stack([model.describe(x) for x in imgs])


# ---------------------------------------------------------------- part 2: weights


class _Mapper:
    """A real SubmapChain fitted to an analytic room (walls + a sphere), one region per round."""

    def __init__(self, preset: str, iters: int, points: int, seed: int = 0):
        import torch

        from mcnd.field.bounds import Box
        from mcnd.field.hybrid import SubmapChain
        from mcnd.mapping.adam import Adam

        torch.manual_seed(seed)
        cfg = make_config(preset)
        self.torch = torch
        self.lo, self.hi = np.array([-2.5, -2.0, 0.0]), np.array([2.5, 2.0, 2.6])
        self.chain = SubmapChain(cfg.field)
        self.chain.add(Box(self.lo - 0.2, self.hi + 0.2))
        self.opt = Adam(self.chain.parameters(), lr=cfg.mapping.lr)
        self.iters, self.points, self.trunc = iters, points, cfg.mapping.truncation_m
        self.rng = np.random.default_rng(seed)
        self.what = f"mcnd.field SubmapChain, preset {preset}"

    def state(self) -> dict[str, np.ndarray]:
        return self.chain.state()

    def _sdf(self, p: np.ndarray) -> np.ndarray:
        walls = np.minimum((p - self.lo).min(1), (self.hi - p).min(1))
        sphere = np.linalg.norm(p - np.array([0.5, 0.3, 0.8]), axis=1) - 0.5
        return np.minimum(walls, sphere)

    def round(self, r: int, rounds: int) -> None:
        """Mapping iterations on points near surfaces around the r-th viewpoint of a loop."""
        torch = self.torch
        a = 2 * np.pi * r / rounds
        centre = np.array([1.2 * np.cos(a), 1.0 * np.sin(a), 1.3])
        for _ in range(self.iters):
            p = centre + self.rng.normal(0, 0.8, (self.points * 4, 3))
            p = np.clip(p, self.lo, self.hi)
            s = self._sdf(p)
            near = np.argsort(np.abs(s))[: self.points]  # near-surface samples, like rays
            p, s = p[near], s[near]
            target = torch.from_numpy(np.clip(s / self.trunc, -1, 1)).float()
            colour = torch.from_numpy(0.5 + 0.4 * np.sin(3 * p)).float()
            out = self.chain.query(torch.from_numpy(p).float())
            loss = (out.sdf - target).abs().mean() + 5 * ((out.rgb - colour) ** 2).mean()
            self.opt.zero_grad()
            loss.backward()
            self.opt.step()


class _SizesOnly:
    """Fallback without mcnd.field: arrays of the preset's sizes, moved by sparse random updates."""

    def __init__(self, preset: str, iters: int, points: int, seed: int = 0):
        f = make_config(preset).field
        self.rng = np.random.default_rng(seed)
        rng = self.rng
        self.w = {
            "grid_geo": rng.uniform(-1e-4, 1e-4, (f.hash_levels, 2**f.hash_log2_size, f.hash_features)),
            "grid_col": rng.uniform(-1e-4, 1e-4, (f.hash_color_levels, 2**f.hash_color_log2_size, f.hash_features)),
            "tri": rng.normal(0, 0.01, (6, f.triplane_channels, 24, 24)),
            "mlp": rng.normal(0, 0.1, (4, f.hidden, f.hidden)),
        }  # fmt: skip
        self.w = {k: v.astype(np.float32) for k, v in self.w.items()}
        self.frac = min(1.0, iters * points * 8 / self.w["grid_geo"][0].shape[0] / 4)
        self.what = f"random arrays of preset {preset}'s sizes (mcnd.field not importable)"

    def state(self) -> dict[str, np.ndarray]:
        return {k: v.copy() for k, v in self.w.items()}

    def round(self, r: int, rounds: int) -> None:
        for k, v in self.w.items():
            rows = v.reshape(-1, v.shape[-1])
            sel = self.rng.uniform(size=len(rows)) < (self.frac if k.startswith("grid") else 1.0)
            rows[sel] += self.rng.normal(0, 1e-3, (int(sel.sum()), rows.shape[1])).astype(
                np.float32
            )


def _values_sent(msg) -> int:
    """Parameter values a WeightsDelta carries (all of them for a WeightsFull)."""
    if hasattr(msg, "entries"):
        return sum(e.values.size for e in msg.entries)
    return sum(v.size for v in msg.tensors.values())


def weights_exchange(preset: str, rounds: int, iters: int, points: int) -> dict:
    try:
        mapper: _Mapper | _SizesOnly = _Mapper(preset, iters, points)
    except ImportError:
        mapper = _SizesOnly(preset, iters, points)
    fc = make_config(preset).fusion
    schemes = {
        "int8": DeltaEncoder(mode="int8"),
        "fp16": DeltaEncoder(mode="fp16"),
        "int8 skip<1e-4": DeltaEncoder(mode="int8", skip_below=1e-4),
        "int8, fp16 first": DeltaEncoder(mode="int8", full_dtype="float16"),
        # the daemon's: rows that moved > send_min_change, a coarse first snapshot
        "daemon (fusion.send_*)": DeltaEncoder(
            mode="int8", skip_below=fc.send_min_change, full_step=fc.send_full_step
        ),
    }
    state = mapper.state()
    n_params = sum(v.size for v in state.values())
    full0 = len(encode(full_snapshot(state, 1), 1, 1))
    held = {k: None for k in schemes}
    sent = {k: 0 for k in schemes}
    sent["full fp32"] = 0
    for k, enc in schemes.items():
        data = encode(enc.encode(state, 1, since=0), 1, 1)
        held[k] = apply(None, decode(data).msg)
        sent[k] += len(data)
    sent["full fp32"] += full0
    rows = []
    t0 = time.time()
    for r in range(1, rounds + 1):
        mapper.round(r, rounds)
        state = mapper.state()
        v = r + 1
        sent["full fp32"] += len(encode(full_snapshot(state, v), 1, v))
        row = {"round": r, "full fp32": {"MB": sent["full fp32"] / MB, "rel_err": 0.0}}
        for k, enc in schemes.items():
            msg = enc.encode(state, v, since=held[k].version)
            data = encode(msg, 1, v)
            sent[k] += len(data)
            held[k] = apply(held[k], msg)
            row[k] = {
                "MB": sent[k] / MB,
                "rel_err": relative_error(held[k], state),
                "round_MB": len(data) / MB,
                "values_sent": _values_sent(msg) / n_params,
            }
        rows.append(row)
    return {
        "field": mapper.what,
        "params": int(n_params),
        "raw_fp32_MB": n_params * 4 / MB,
        "full_frame_MB": full0 / MB,
        "iters_per_round": iters,
        "points_per_iter": points,
        "seconds": time.time() - t0,
        "rounds": rows,
    }


# ---------------------------------------------------------------- main


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--rounds", type=int, default=20)
    ap.add_argument("--iters", type=int, default=10, help="mapping iterations per round")
    ap.add_argument("--points", type=int, default=4096, help="samples per iteration")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:
        pass

    kf_rows, what = keyframe_bytes()
    print(f"## Bytes per keyframe by channel ({what})\n")
    print("| channel | message | frame bytes | bytes / keyframe |")
    print("|---|---|---:|---:|")
    for ch, name, b, per in kf_rows:
        print(f"| {ch} | {name} | {b} | {'-' if np.isnan(per) else f'{per:.0f}'} |")
    print(f"\n({PAPER})\n")

    w = weights_exchange(args.preset, args.rounds, args.iters, args.points)
    print(f"## Weight exchange for one map ({w['field']})\n")
    print(
        f"{w['params']} parameters = {w['raw_fp32_MB']:.2f} MB fp32; one full frame "
        f"{w['full_frame_MB']:.2f} MB; {w['iters_per_round']} mapping iterations of "
        f"{w['points_per_iter']} samples per round; every scheme starts with one full "
        f"snapshot (round 0, fp32 unless named). Cumulative MB on the wire, and the peer's "
        f"relative error:\n"
    )
    schemes = [k for k in w["rounds"][0] if k != "round"]
    print("| after round | " + " | ".join(f"{s} MB | {s} rel err" for s in schemes) + " |")
    print("|---:|" + "---:|---:|" * len(schemes))
    for row in w["rounds"]:
        if row["round"] in (1, 5, 20) or row["round"] == args.rounds:
            cells = " | ".join(f"{row[s]['MB']:.3f} | {row[s]['rel_err']:.2e}" for s in schemes)
            print(f"| {row['round']} | {cells} |")
    last = w["rounds"][-1]
    print("\nlast round alone: " + ", ".join(
        f"{s} {last[s]['round_MB']:.3f} MB ({100 * last[s]['values_sent']:.0f} % of values)"
        for s in schemes
        if "round_MB" in last[s]
    ) + f"; full fp32 {w['full_frame_MB']:.3f} MB")  # fmt: skip
    if args.json:
        args.json.write_text(json.dumps({"keyframe": kf_rows, "weights": w}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
