"""Soak: N daemons on this machine for a long sequence, memory over time, budgets (issue #11 item 6).

    nice -n 5 .venv/bin/python bench/soak.py [--agents 4] [--frames 600] [--size 160x120]
        [--budget 250kB/s] [--every 3] [--warmup 100] [--set K=V ...] [--work DIR] [--json OUT]

The swarm is bench/scaling.py's (same synthetic scene, same `mcnd launch`, same
per-agent rows: fps over the SLAM loop, CPU share, peak RSS, ATE). While it runs,
every `--every` seconds each daemon's RSS (/proc/PID/status VmRSS; the pid from its
status.json) is sampled with its frame and state (each sample also goes to
WORK/soak_N.samples.jsonl as it is taken: a cut run keeps its curve). At the end, per agent:

- the RSS curve (at every 100 frames), RSS at the end of warm-up (the first sample at
  frame >= --warmup) and at the end of the SLAM loop (the last sample in state
  running), and the slope of a least-squares line through the running samples after
  warm-up, in MB per 100 frames (flat: |slope| small against the RSS); the median of
  each 100-frame bin and the slope of those medians, of the RSS and of status.json's
  rss_trimmed_mb (the RSS after the daemon's last heap trim: what is in use, without
  the 50-150 MB of a frame's freed temporaries a sample may catch);
- the exit code (from the launch's log);
- per link (links.json): the most bytes sent in any 5 s window (sliding, the link's
  exact max_5s_bytes, kept as it sends) against the budget's bound rate x 5 s + burst, and
  the fixed 5 s windows over rate x 5 s (a bucket may spend its burst in one);
- starved: an agent whose fps is under half the fastest one's (issue #12's 2x rule);
- with --memory-every: memory.jsonl's attributes that grew most, and the growth after
  warm-up by part (`growth_parts`: file-backed code pages, glibc's heap in use, CPython's
  arenas and their unused pools, the anonymous rest), per 100 frames and per keyframe.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.scaling import agent_rows, launch_log, proc_sample, run_swarm, synth  # noqa: E402
from mcnd.agent import memprobe  # noqa: E402

WINDOW_S = 5.0


def sample_daemons(
    proc: subprocess.Popen, out: Path, n: int, every_s: float, log: Path | None = None
) -> dict:
    """Until proc ends: {agent: [(t_s, frame, state, rss_mb, cpu_s, keyframes,
    rss_trimmed_mb, data_mb, malloc_used_mb, data_by_kind_mb, rss_anon_trimmed_mb), ...]}
    (from rss_trimmed_mb on: status.json's, taken at the daemon's last heap trim: the RSS
    then, the data in use by design (mcnd.agent.memprobe.data_bytes), glibc's heap in use,
    the anonymous RSS: without the code pages a run touches first); log:
    each sample also appended there as a JSON line [agent, ...] (kept if the run is cut)."""
    from mcnd.agent.launch import read_status

    samples: dict[int, list] = {k: [] for k in range(1, n + 1)}
    t0 = time.monotonic()
    while proc.poll() is None:
        for k in samples:
            st = read_status(out / f"agent{k}")
            if not st or "pid" not in st:
                continue
            try:
                rss, cpu = proc_sample(int(st["pid"]))
            except (OSError, ValueError, IndexError):
                continue  # gone (or not yet the daemon's own status.json)
            t = time.monotonic() - t0
            x = (t, st.get("frame", 0), st.get("state"), rss, cpu, st.get("keyframes"),
                 st.get("rss_trimmed_mb"), st.get("data_mb"), st.get("malloc_used_mb"),
                 st.get("data_by_kind_mb"), st.get("rss_anon_trimmed_mb"))  # fmt: skip
            samples[k].append(x)
            if log is not None:
                with open(log, "a") as f:
                    f.write(json.dumps([k, *x]) + "\n")
        time.sleep(every_s)
    return samples


def exit_codes(log: Path, n: int) -> dict[int, int | None]:
    """Each daemon's exit code as `mcnd launch` reported it (None: not reported)."""
    codes: dict[int, int | None] = {k: None for k in range(1, n + 1)}
    for line in log.read_text(errors="replace").splitlines():
        m = re.match(r"agent (\d+): .*\bexit 0$", line)
        if m:
            codes[int(m.group(1))] = 0
        m = re.match(r"agent (\d+): DIED with exit code (-?\d+)", line)
        if m:
            codes[int(m.group(1))] = int(m.group(2))
    return codes


def rss_summary(s: list, warmup: int, n_frames: int) -> dict:
    """RSS at warm-up / end of the SLAM loop, slope MB per 100 frames, the curve by 100 frames.

    s: sample_daemons' samples of one daemon. The SLAM loop's samples: state running
    before its last frame is done (from then on, still "running", the pipeline writes
    its outputs: the end-of-run mesh and evaluation; then the linger; their RSS is in
    `final_mb` / `peak_mb`)."""
    import numpy as np

    run = []
    for x in s:
        if x[2] == "running":
            if x[1] >= n_frames:
                break
            run.append(x)
    after = [x for x in run if x[1] >= warmup]
    res: dict = {"samples": len(s), "peak_mb": max((x[3] for x in s), default=None)}
    if after:
        res["warmup_mb"], res["warmup_frame"] = after[0][3], after[0][1]
        res["end_mb"], res["end_frame"] = after[-1][3], after[-1][1]
        if len(after[0]) > 5:  # keyframes sampled too
            res["warmup_kf"], res["end_kf"] = after[0][5], after[-1][5]
    if len(after) >= 3 and after[-1][1] > after[0][1]:
        f = np.array([x[1] for x in after], float)
        r = np.array([x[3] for x in after], float)
        res["slope_mb_per_100f"] = float(np.polyfit(f, r, 1)[0] * 100)

    def col(x, i):  # i: an index into a sample, or a function of one
        if callable(i):
            return i(x)
        return x[i] if len(x) > i else None

    def minus(a, b):  # x[a] - x[b] when both were reported
        return lambda x: None if col(x, a) is None or col(x, b) is None else x[a] - x[b]

    cols = (("bins", 3), ("trimmed_bins", 6), ("data_bins", 7), ("trimmed_minus_data_bins",
            minus(6, 7)), ("malloc_used_bins", 8), ("trimmed_minus_malloc_bins", minus(6, 8)),
            ("anon_bins", 10), ("anon_minus_data_bins", minus(10, 7)))  # fmt: skip
    for name, i in cols:  # medians of 100-frame bins, their slope
        bins = {}
        for lo in range(0, n_frames, 100):
            b = [col(x, i) for x in run if lo <= x[1] < lo + 100]
            b = [v for v in b if v is not None]
            if b:
                bins[lo] = round(float(np.median(b)), 1)
        res[name] = bins
        late = [(lo + 50, m) for lo, m in bins.items() if lo >= warmup]
        if len(late) > 1:
            res[f"{name}_slope"] = float(np.polyfit(*zip(*late, strict=True), 1)[0] * 100)
    kinds = [x for x in after if len(x) > 9 and x[9]]
    if len(kinds) >= 2 and kinds[-1][1] > kinds[0][1]:  # data by kind: MB / 100 frames, MB at end
        a, b, span = kinds[0][9], kinds[-1][9], (kinds[-1][1] - kinds[0][1]) / 100
        res["data_kinds"] = {k: [round((b.get(k, 0) - a.get(k, 0)) / span, 3), b.get(k, 0)]
                             for k in sorted({*a, *b})}  # fmt: skip
    curve = {}
    for at in range(0, n_frames + 1, 100):
        near = [x for x in run if x[1] >= at]
        if near:
            curve[at] = round(near[0][3])
    res["curve"] = curve
    res["final_mb"] = s[-1][3] if s else None  # the last sample (mesh, linger included)
    return res


def link_windows(out: Path, n: int) -> list[dict]:
    """Per link: max sliding 5 s bytes vs rate x 5 s + burst, fixed 5 s windows over rate x 5 s."""
    from mcnd.eval.linkreport import binned_rate, max_window_bytes

    rows = []
    for k in range(1, n + 1):
        links = json.loads((out / f"agent{k}" / "links.json").read_text()).get("links", {})
        for dst, l in sorted(links.items(), key=lambda kv: int(kv[0])):
            series, rate, burst = l["series"], l["budget_Bps"], l["burst_bytes"]
            t_end = series[-1][0] if series else 0.0
            _, rates = binned_rate(series, WINDOW_S, t_end)
            win = [r * WINDOW_S for r in rates]
            rows.append(
                {
                    "src": k,
                    "dst": int(dst),
                    "sent_bytes": l["sent_bytes"],
                    "rate_Bps": rate,
                    "burst_bytes": burst,
                    "max_5s_bytes": l["max_5s_bytes"]
                    if "max_5s_bytes" in l
                    else max_window_bytes(series, WINDOW_S),
                    "bound_5s_bytes": None if rate is None else rate * WINDOW_S + burst,
                    "mean_5s_bytes": sum(win) / len(win) if win else 0.0,
                    "windows": len(win),
                    "windows_over_rate": 0
                    if rate is None
                    else sum(w > rate * WINDOW_S for w in win),
                    "deferred_bytes": l["deferred_bytes"],
                    "abandoned_bytes": l["abandoned_bytes"],
                    "max_delay_s": l["max_delay_s"],
                    "dropped": sum(l["dropped"].values()),
                }
            )
    return rows


def report(doc: dict, warmup: int) -> None:
    """Print the soak's tables from its document (what --json saved)."""
    n, frames = doc["agents"], doc["frames"]
    rows, links = doc["rows"], doc["links"]
    codes = {int(k): v for k, v in doc["exit_codes"].items()}
    samples = {int(k): v for k, v in doc["samples"].items()}
    rss = {k: rss_summary(samples.get(k, []), warmup, frames) for k in range(1, n + 1)}
    doc["rss"] = {str(k): v for k, v in rss.items()}
    fps = [r["fps"] for r in rows if r["fps"]]
    doc["starved"] = starved = bool(fps) and min(fps) < 0.5 * max(fps)

    def f(x, spec):
        return format(x, spec) if x is not None else "-"

    print(f"\n== soak: {n} agents x {frames} frames {doc['size']}, budget {doc['budget']}: launch"
          f" {doc['wall_s']:.0f} s wall (load {doc['load']:.1f} before), launch exit {doc['launch_rc']}")  # fmt: skip
    print(f"  RSS MB: at the first sample at frame >= {warmup} (wu), at the end of the SLAM loop,"
          " slope of a line through the SLAM-loop samples after warm-up, peak over the run")  # fmt: skip
    print(f"  {'agent':>5} {'exit':>4} {'state':>6} {'frames':>6} {'kf':>4} {'fps':>5} {'CPU s':>6}"
          f" {'RSS@wu':>7} {'RSS end':>7} {'MB/100f':>7} {'peak':>6} {'ATE cm':>7}  RSS by 100 frames")  # fmt: skip
    for r in rows:
        s = rss[r["agent"]]
        curve = " ".join(f"{fr}:{mb}" for fr, mb in s["curve"].items())
        print(
            f"  {r['agent']:>5} {f(codes[r['agent']], '>4')} {str(r['state'])[:6]:>6}"
            f" {r['frames']:>6} {r['keyframes']:>4} {f(r['fps'], '5.2f')} {f(r['cpu_s'], '6.0f')}"
            f" {f(s.get('warmup_mb'), '7.0f')} {f(s.get('end_mb'), '7.0f')}"
            f" {f(s.get('slope_mb_per_100f'), '7.1f')} {f(s['peak_mb'], '6.0f')}"
            f" {f(r['ate_cm'], '7.3f')}  {curve}"
        )
    print("  RSS medians of each 100-frame bin (robust to single samples; 'trimmed': the"
          " daemon's RSS after its last heap trim, in status.json), slope of the medians after"
          " warm-up, MB / 100 frames:")  # fmt: skip
    print("  (data: what the map holds by design at that trim, memprobe.data_bytes; malloc_used:"
          " glibc's heap in use; trimmed_minus_*: the RSS those do not explain; anon: the"
          " trimmed RSS less file-backed pages, code and libraries first used as a run goes)")  # fmt: skip
    for r in rows:
        s = rss[r["agent"]]
        for name in ("bins", "trimmed_bins", "data_bins", "trimmed_minus_data_bins",
                     "malloc_used_bins", "trimmed_minus_malloc_bins", "anon_bins",
                     "anon_minus_data_bins"):  # fmt: skip
            if s.get(name):
                meds = " ".join(f"{lo}:{m:.0f}" for lo, m in s[name].items())
                print(f"  {r['agent']:>5} {name:>25} {f(s.get(name + '_slope'), '6.2f')}  {meds}")
    for r in rows:
        dk = rss[r["agent"]].get("data_kinds")
        if dk:
            print(f"  {r['agent']:>5} data by kind, MB / 100 frames after warm-up (MB at the end): "
                  + ", ".join(f"{k} {g:+.3f} ({mb:.2f})" for k, (g, mb) in dk.items()))  # fmt: skip
    print(f"  fps spread: max/min {max(fps) / min(fps):.2f}" if fps else "  no fps",
          "(an agent STARVES: under half the fastest)" if starved else "(none starved)")  # fmt: skip
    held = all(
        l["bound_5s_bytes"] is None or l["max_5s_bytes"] <= l["bound_5s_bytes"] for l in links
    )
    print(f"\n  links: max bytes in any 5 s window vs rate x 5 s + burst: "
          f"{'held on every link' if held else 'EXCEEDED'}")  # fmt: skip
    print(f"  {'link':>6} {'sent kB':>8} {'max 5s kB':>9} {'bound kB':>8} {'mean 5s kB':>10}"
          f" {'windows':>7} {'>rate':>5} {'deferred kB':>11} {'aband.':>6} {'delay s':>7} {'drops':>5}")  # fmt: skip
    for l in links:
        print(
            f"  {l['src']:>2}->{l['dst']:<2} {l['sent_bytes'] / 1e3:8.0f} {l['max_5s_bytes'] / 1e3:9.1f}"
            f" {f(l['bound_5s_bytes'] and l['bound_5s_bytes'] / 1e3, '8.1f')}"
            f" {l['mean_5s_bytes'] / 1e3:10.1f} {l['windows']:>7} {l['windows_over_rate']:>5}"
            f" {l['deferred_bytes'] / 1e3:11.1f} {l['abandoned_bytes']:>6} {l['max_delay_s']:7.2f}"
            f" {l['dropped']:>5}"
        )


def growth_parts(samples: list[dict], warmup: int, n_frames: int | None = None) -> dict:
    """What the RSS growth after warm-up is made of, from memory.jsonl's running samples (gc
    + heap trim before each): between the first at frame >= warmup and the last, per part
    (MB / 100 frames, kB / keyframe): the trimmed RSS; file-backed pages (code and libraries
    used for the first time: clean, shared by the daemons, not memory in use); anonymous;
    of it glibc's heap in use (less the keyframe store's reserved rows not written yet),
    CPython's arenas (live objects, free blocks, unused pools), and the anonymous rest
    (heap pages freed but not given back, thread stacks, other mappings). The samples
    from frame n_frames on are left out (as rss_summary does: the last frame's sample
    holds the end-of-run phase's temporaries). {} with fewer than two such samples or a
    sample without these fields."""
    run = [x for x in samples if not x.get("final") and x["frame"] >= warmup]
    run = [x for x in run if n_frames is None or x["frame"] < n_frames]
    need = ("rss_trimmed_mb", "rss_anon_mb", "rss_file_mb", "malloc_used_mb", "keyframes")
    if len(run) < 2 or any(k not in x for x in (run[0], run[-1]) for k in need):
        return {}

    def parts(x: dict) -> dict:
        heap = x["malloc_used_mb"] - x.get("store_unwritten_mb", 0.0)
        arena = x.get("pymalloc_arena_mb", 0.0)
        return {"trimmed": x["rss_trimmed_mb"], "file": x["rss_file_mb"],
                "anon": x["rss_anon_mb"], "heap_in_use": heap, "arenas": arena,
                "arena_live": x.get("pymalloc_used_mb", 0.0),
                "arena_unused_pools": x.get("pymalloc_empty_pool_mb", 0.0),
                "anon_rest": x["rss_anon_mb"] - heap - arena}  # fmt: skip

    a, b = run[0], run[-1]
    frames = b["frame"] - a["frame"]
    kfs = b["keyframes"] - a["keyframes"]
    pa, pb = parts(a), parts(b)
    return {"frames": (a["frame"], b["frame"]), "keyframes": kfs,
            "parts": {k: (100 * (pb[k] - pa[k]) / max(frames, 1),
                          1e3 * (pb[k] - pa[k]) / max(kfs, 1)) for k in pa}}  # fmt: skip


def memory_report(
    out: Path, n: int, warmup: int, top: int = 12, n_frames: int | None = None
) -> None:
    """Per agent, the attributes whose held bytes grew most (memory.jsonl, --memory-every):
    MB per 100 frames between the first sample at frame >= warmup and the last one."""
    print("\n  held by attribute (memory.jsonl: buffers and Python objects), growth after"
          " warm-up, MB / 100 frames, and MB at the last sample:")  # fmt: skip
    for k in range(1, n + 1):
        path = out / f"agent{k}" / "memory.jsonl"
        if not path.is_file():
            print(f"  {k:>5} no memory.jsonl")
            continue
        samples = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
        rows = memprobe.growth(samples, warmup)
        total = sum(r[1] for r in rows)
        last = samples[-1] if samples else {}
        walk = sum(x.get("walk_s", 0) for x in samples)
        print(f"  agent {k}: {len(samples)} samples (frames {samples[0]['frame']}-{last['frame']},"
              f" walks {walk:.1f} s), all attributes {total:+.2f} MB/100f,"
              f" RSS {samples[0]['rss_mb']:.0f} -> {last['rss_mb']:.0f} MB")  # fmt: skip
        cols = ("rss_mb", "rss_trimmed_mb", "rss_anon_mb", "malloc_used_mb", "malloc_free_mb",
                "torch_live_mb", "held_mb", "pymalloc_arena_mb", "pymalloc_used_mb", "py_objects",
                "os_threads")  # fmt: skip
        have = [c for c in cols if c in last]
        if have:  # what the RSS is made of, at each sample
            print(f"      {'frame':>5} " + " ".join(f"{c.replace('_mb', ''):>14}" for c in have))
            for x in samples:
                print(f"      {x['frame']:>5} " + " ".join(f"{x.get(c, 0):>14}" for c in have))
        parts = growth_parts(samples, warmup, n_frames)
        if parts:
            print(f"      growth by part, frames {parts['frames'][0]} -> {parts['frames'][1]}"
                  f" ({parts['keyframes']} keyframes), MB / 100 frames (kB / keyframe): "
                  + ", ".join(f"{k} {v[0]:+.2f} ({v[1]:+.1f})" for k, v in parts["parts"].items()))  # fmt: skip
        for name, mb, now in rows[:top]:
            print(f"      {name:52s} {mb:+7.3f} {now / 1e6:8.2f}")
        run = [x for x in samples if not x.get("final") and x["frame"] >= warmup]
        if len(run) > 1 and run[0].get("py_types") and run[-1].get("py_types"):
            a, b = run[0]["py_types"], run[-1]["py_types"]
            d = sorted(((b.get(t, 0) - a.get(t, 0), t) for t in {*a, *b}), reverse=True)
            print(f"      Python objects by type, frame {run[0]['frame']} -> {run[-1]['frame']}"
                  " (types of 200 or more): "
                  + ", ".join(f"{t} {n:+d}" for n, t in d[:8] if n))  # fmt: skip
        run = [x for x in samples if not x.get("final")]
        if run and last.get("final"):  # after the linger: what the peers' final state adds
            a, b = run[-1]["held"], last["held"]
            end = sorted(((b.get(k, 0) - a.get(k, 0), k) for k in {*a, *b}), reverse=True)
            print("      after the linger (MB more than at the last sample while running): "
                  + ", ".join(f"{k} {d / 1e6:+.1f}" for d, k in end[:5]))  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--agents", type=int, default=4)
    ap.add_argument("--frames", type=int, default=600)
    ap.add_argument("--size", default="160x120")
    ap.add_argument("--budget", default="250kB/s")
    ap.add_argument("--linger", type=float, default=5.0)
    ap.add_argument("--every", type=float, default=3.0, help="RSS sample period, seconds")
    ap.add_argument("--warmup", type=int, default=100, help="frames of warm-up")
    ap.add_argument("--set", dest="sets", action="append", default=[], metavar="K=V")
    ap.add_argument("--work", type=Path, default=Path("/tmp/mcnd_bench_soak"))
    ap.add_argument("--json", type=Path, help="save the samples and figures here")
    ap.add_argument("--report", type=Path, metavar="JSON", help="only print a saved run's tables")
    ap.add_argument("--max-frames", type=int, default=0, metavar="N",
                    help="run the first N frames of the --frames scene (0: all)")  # fmt: skip
    ap.add_argument("--memory-every", type=int, default=0, metavar="N",
                    help="each daemon writes memory.jsonl by attribute every N frames (0: off)")  # fmt: skip
    a = ap.parse_args()
    if a.report is not None:
        report(json.loads(a.report.read_text()), a.warmup)
        return
    a.work.mkdir(parents=True, exist_ok=True)
    n = a.agents
    scene = synth(a.work, n, a.frames, a.size)
    out = a.work / f"soak_{n}"
    got: dict = {}

    samples_log = a.work / f"soak_{n}.samples.jsonl"
    samples_log.unlink(missing_ok=True)

    def watch(proc):
        got.update(sample_daemons(proc, out, n, a.every, samples_log))

    if a.memory_every > 0:  # the daemons inherit it (mcnd.agent.memprobe)
        os.environ[memprobe.ENV] = str(a.memory_every)
    extra = ["--max-frames", str(a.max_frames)] if a.max_frames > 0 else []
    wall, load, rc = run_swarm(scene, out, n, a.budget, a.linger, a.sets, watch=watch, extra=extra)
    doc = {"agents": n, "frames": a.max_frames or a.frames, "size": a.size, "budget": a.budget, "sets": a.sets,
           "wall_s": wall, "load": load, "launch_rc": rc,
           "exit_codes": exit_codes(launch_log(out), n), "rows": agent_rows(scene, out, n, wall),
           "links": link_windows(out, n), "samples": got}  # fmt: skip
    if a.json:  # first: the samples are kept even if the report fails
        a.json.write_text(json.dumps(doc, indent=1))
    report(doc, a.warmup)
    if a.memory_every > 0:
        memory_report(out, n, a.warmup, n_frames=a.max_frames or a.frames)
    if a.json:
        a.json.write_text(json.dumps(doc, indent=1))


if __name__ == "__main__":
    main()
