"""CPU time of one mapping iteration, the field's C kernels against the torch code, in one run.

    .venv/bin/python bench/map_iter.py SEQ [--frames 12] [--iters 40] [--repeat 3] [--preset cpu]

Maps the first --frames frames of SEQ (GT poses, so no tracker runs), then times
mapper.map(frame, pose, iters) on the next frame: rows alternate the C kernels
(mcnd/field/native.c) and the torch implementations (what MCND_NATIVE=0 runs), --repeat
times each, and print user and sys ms an iteration, minor page faults, and the ratio.
One torch thread. Both rows train the same field from the same state: each row restores
the mapper's state first.
"""

from __future__ import annotations

import argparse
import copy
import os
import resource
import statistics


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("seq", help="an RGB-D sequence with GT poses (e.g. runs/demo/scene/agent1)")
    ap.add_argument("--frames", type=int, default=12)
    ap.add_argument("--iters", type=int, default=40)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--preset", default="cpu")
    args = ap.parse_args()

    from mcnd.agent.pipeline import Pipeline, make_pose_source, setup_torch
    from mcnd.config import load_config
    from mcnd.data import open_sequence
    from mcnd.field import native

    cfg = load_config(args.preset, None, [])
    setup_torch(1)
    seq = open_sequence(args.seq, None)
    if not seq.has_gt_poses:
        raise SystemExit(f"error: {args.seq}: no GT poses")
    pipe = Pipeline.from_config(cfg, seq.intrinsics, make_pose_source(cfg, seq.intrinsics, True))
    for i in range(args.frames):
        pipe.step(seq.frame(i))
    frame, pose = seq.frame(args.frames), seq.gt_poses()[args.frames]
    start = copy.deepcopy(pipe.snapshot())
    has_c = native.kernels() is not None
    if not has_c:
        print("no C kernels (no compiler or MCND_NATIVE=0): the torch row only")
    rows: dict[str, list[tuple[float, float, float]]] = {"C": [], "torch": []}
    for _ in range(args.repeat):
        for name in ("C", "torch") if has_c else ("torch",):
            os.environ["MCND_NATIVE"] = "1" if name == "C" else "0"
            native.kernels.cache_clear()
            pipe.restore(copy.deepcopy(start))
            pipe.mapper.map(frame, pose, 3)  # warm-up
            r0 = resource.getrusage(resource.RUSAGE_SELF)
            pipe.mapper.map(frame, pose, args.iters)
            r1 = resource.getrusage(resource.RUSAGE_SELF)
            n = args.iters
            rows[name].append(
                (
                    (r1.ru_utime - r0.ru_utime) / n * 1e3,
                    (r1.ru_stime - r0.ru_stime) / n * 1e3,
                    (r1.ru_minflt - r0.ru_minflt) / n,
                )
            )
    os.environ.pop("MCND_NATIVE", None)
    print(f"mapping iteration, preset {args.preset}, {cfg.mapping.rays} rays, one thread")
    print(f"{'kernels':<8}{'user ms':>10}{'sys ms':>9}{'minflt':>9}   (median of {args.repeat})")
    med = {}
    for name, vals in rows.items():
        if not vals:
            continue
        u, s, f = (statistics.median(v[k] for v in vals) for k in range(3))
        med[name] = u + s
        print(f"{name:<8}{u:>10.1f}{s:>9.1f}{f:>9.0f}")
    if len(med) == 2:
        print(f"torch / C (user+sys): {med['torch'] / med['C']:.2f}x")


if __name__ == "__main__":
    main()
