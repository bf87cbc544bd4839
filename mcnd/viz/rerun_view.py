"""Stream a run to a Rerun viewer, or save it as a .rrd recording.

The SLAM thread only puts small typed events on a bounded queue
(`LiveView.camera`, `.keyframe`, `.mesh`, `.link_rate`, `.loop_edge`); a
worker thread turns them into Rerun log calls. A full queue drops the event
and counts it (`dropped`), so a slow viewer, a slow disk or a slow network
never blocks SLAM.

Entities, per agent k (one recording per process; several daemons logging
to one viewer appear side by side, each under its own `agent<k>/`):
- `agent<k>/camera` the current camera (Transform3D + Pinhole), with
  `.../rgb` and `.../depth` (sensor) images every `image_every` frames and
  `.../rendered_depth` when the caller renders one;
- `agent<k>/trajectory` the path so far (LineStrips3D), in the frame the
  caller names (`own` or `global`, one entity each);
- `agent<k>/keyframes` keyframe positions (Points3D);
- `agent<k>/mesh` mesh snapshots (Mesh3D, vertex colours);
- `links/<src>_to_<dst>/<channel>` sent bytes/s (Scalars, a time series);
- `loops/<a>_<b>` inter-agent loop edges, a line between the two keyframes.
Timelines: `frame` (the agent's frame counter) and Rerun's wall clock.
"""

from __future__ import annotations

import queue
import threading
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mcnd.errors import InputError

VIEWERS = ("rerun",)


@dataclass
class CameraEvent:
    frame: int
    pose: np.ndarray  # (4, 4) camera-to-world
    frame_name: str  # "own" or "global"
    rgb: np.ndarray | None  # (H, W, 3) uint8, or None between image frames
    depth: np.ndarray | None  # (H, W) float32 m
    K: np.ndarray  # (3, 3)
    state: str = "ok"  # tracking state


@dataclass
class KeyframeEvent:
    frame: int
    kf_id: int
    position: np.ndarray  # (3,)


@dataclass
class MeshEvent:
    frame: int
    vertices: np.ndarray  # (V, 3)
    faces: np.ndarray  # (F, 3)
    colors: np.ndarray  # (V, 3) float [0, 1]


@dataclass
class ImageEvent:
    frame: int
    name: str  # e.g. "rendered_depth"
    depth: np.ndarray  # (H, W) float32 m


@dataclass
class PathEvent:
    frame: int
    positions: np.ndarray  # (N, 3) the whole path at once (e.g. re-expressed in a new frame)
    last_pose: np.ndarray  # (4, 4) its last camera
    frame_name: str


@dataclass
class LinkRateEvent:
    t_s: float
    dst: int
    channel: str
    Bps: float


@dataclass
class LoopEdgeEvent:
    frame: int
    other: int  # the other agent
    a: np.ndarray  # (3,) this agent's keyframe position (global frame)
    b: np.ndarray  # (3,) the other agent's keyframe position (global frame)


Event = (
    CameraEvent | KeyframeEvent | MeshEvent | ImageEvent | LinkRateEvent | LoopEdgeEvent | PathEvent
)


def _import_rerun():
    try:
        import rerun as rr
    except ImportError:
        raise InputError(
            "--viewer", "rerun-sdk is not installed (pip install 'mcnd[viewer]')"
        ) from None
    return rr


class LiveView:
    """A bounded, non-blocking event sink in front of one Rerun recording stream."""

    def __init__(
        self,
        agent: int,
        rrd: str | Path | None = None,
        addr: str | None = None,
        image_every: int = 10,
        queue_size: int = 256,
        application_id: str = "mcnd",
        recording_id: str | None = None,
    ):
        rr = _import_rerun()
        self._rr = rr
        self.agent = int(agent)
        self.image_every = max(0, int(image_every))
        self.dropped = 0
        self.logged = 0
        self._q: queue.Queue[Event | None] = queue.Queue(maxsize=queue_size)
        self._rec = rr.RecordingStream(application_id, recording_id=recording_id)
        if rrd is not None:
            Path(rrd).parent.mkdir(parents=True, exist_ok=True)
            self._rec.save(str(rrd))
        else:  # a running viewer (`rerun`), at its default address unless given
            self._rec.connect_grpc(addr) if addr else self._rec.connect_grpc()
        self._paths: dict[str, list[np.ndarray]] = {"own": [], "global": []}
        self._kf: dict[int, np.ndarray] = {}
        self._loops: dict[int, list[np.ndarray]] = {}
        self._error: str | None = None
        self._thread = threading.Thread(target=self._run, name=f"viewer-{agent}", daemon=True)
        self._thread.start()

    # ---- the SLAM side: never blocks ------------------------------------------------

    def put(self, ev: Event) -> bool:
        try:
            self._q.put_nowait(ev)
            return True
        except queue.Full:
            self.dropped += 1
            return False

    def wants_images(self, frame: int) -> bool:
        return self.image_every > 0 and frame % self.image_every == 0

    def camera(self, frame, pose, K, rgb=None, depth=None, state="ok", frame_name="own"):
        with_img = self.wants_images(frame)
        self.put(
            CameraEvent(
                frame,
                np.array(pose, np.float64),
                frame_name,
                np.array(rgb) if with_img and rgb is not None else None,
                np.array(depth, np.float32) if with_img and depth is not None else None,
                np.array(K, np.float64),
                state,
            )
        )

    def keyframe(self, frame: int, kf_id: int, position) -> None:
        self.put(KeyframeEvent(frame, int(kf_id), np.array(position, np.float64)))

    def mesh(self, frame: int, mesh) -> None:
        self.put(
            MeshEvent(
                frame, np.asarray(mesh.vertices), np.asarray(mesh.faces), np.asarray(mesh.colors)
            )
        )

    def mesh_file(self, frame: int, path: str | Path) -> None:
        """A mesh written to disk (vertex colours kept); an empty one logs nothing."""
        import open3d as o3d

        with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
            m = o3d.io.read_triangle_mesh(str(path))
        v = np.asarray(m.vertices)
        if len(v):
            c = np.asarray(m.vertex_colors) if m.has_vertex_colors() else np.full_like(v, 0.7)
            self.put(MeshEvent(frame, v, np.asarray(m.triangles), c))

    def image(self, frame: int, name: str, depth) -> None:
        self.put(ImageEvent(frame, name, np.array(depth, np.float32)))

    def link_rate(self, t_s: float, dst: int, channel: str, Bps: float) -> None:
        self.put(LinkRateEvent(float(t_s), int(dst), channel, float(Bps)))

    def path(self, frame: int, poses, frame_name: str = "global") -> None:
        """A whole trajectory (N, 4, 4) at once, replacing the path logged so far."""
        P = np.asarray(poses, np.float64)
        if len(P):
            self.put(PathEvent(frame, P[:, :3, 3].copy(), P[-1].copy(), frame_name))

    def loop_edge(self, frame: int, other: int, a, b) -> None:
        self.put(LoopEdgeEvent(frame, int(other), np.array(a, float), np.array(b, float)))

    def close(self, timeout_s: float = 30.0) -> None:
        """Log what is queued, then flush and close the recording."""
        try:
            self._q.put(None, timeout=timeout_s)
        except queue.Full:
            pass
        self._thread.join(timeout=timeout_s)
        try:
            self._rec.flush()
            self._rec.disconnect()
        except Exception:  # a viewer that went away must not fail the run
            pass

    def __enter__(self) -> LiveView:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ---- the worker: Rerun calls ----------------------------------------------------

    def _run(self) -> None:
        while True:
            ev = self._q.get()
            if ev is None:
                return
            try:
                self._log(ev)
                self.logged += 1
            except Exception as e:  # keep going; remember the first failure
                self._error = self._error or f"{type(e).__name__}: {e}"

    def _log(self, ev: Event) -> None:
        rr, rec, root = self._rr, self._rec, f"agent{self.agent}"
        if isinstance(ev, LinkRateEvent):
            rec.set_time("link_s", duration=ev.t_s)
            rec.log(f"links/{self.agent}_to_{ev.dst}/{ev.channel}", rr.Scalars(ev.Bps / 1e3))
            return
        rec.set_time("frame", sequence=ev.frame)
        if isinstance(ev, CameraEvent):
            R, t = ev.pose[:3, :3], ev.pose[:3, 3]
            cam = f"{root}/camera" if ev.frame_name == "own" else f"{root}/camera_{ev.frame_name}"
            rec.log(cam, rr.Transform3D(translation=t, mat3x3=R))
            if ev.rgb is not None or ev.depth is not None:
                h, w = (ev.rgb if ev.rgb is not None else ev.depth).shape[:2]
                rec.log(
                    cam,
                    rr.Pinhole(
                        image_from_camera=ev.K,
                        resolution=[w, h],
                        camera_xyz=rr.ViewCoordinates.RDF,
                    ),
                )
            if ev.rgb is not None:
                rec.log(f"{cam}/rgb", rr.Image(ev.rgb))
            if ev.depth is not None:
                rec.log(f"{cam}/depth", rr.DepthImage(ev.depth, meter=1.0))
            path = self._paths.setdefault(ev.frame_name, [])
            path.append(t.copy())
            name = "trajectory" if ev.frame_name == "own" else f"trajectory_{ev.frame_name}"
            rec.log(f"{root}/{name}", rr.LineStrips3D([np.asarray(path)]))
            rec.log(f"{root}/tracking_state", rr.TextLog(ev.state))
        elif isinstance(ev, KeyframeEvent):
            self._kf[ev.kf_id] = ev.position
            rec.log(f"{root}/keyframes", rr.Points3D(np.asarray(list(self._kf.values()))))
        elif isinstance(ev, MeshEvent):
            rec.log(
                f"{root}/mesh",
                rr.Mesh3D(
                    vertex_positions=ev.vertices.astype(np.float32),
                    triangle_indices=ev.faces.astype(np.uint32),
                    vertex_colors=(np.clip(ev.colors, 0, 1) * 255).astype(np.uint8),
                ),
            )
        elif isinstance(ev, ImageEvent):
            rec.log(f"{root}/camera/{ev.name}", rr.DepthImage(ev.depth, meter=1.0))
        elif isinstance(ev, PathEvent):
            cam = f"{root}/camera" if ev.frame_name == "own" else f"{root}/camera_{ev.frame_name}"
            name = "trajectory" if ev.frame_name == "own" else f"trajectory_{ev.frame_name}"
            rec.log(
                cam, rr.Transform3D(translation=ev.last_pose[:3, 3], mat3x3=ev.last_pose[:3, :3])
            )
            self._paths[ev.frame_name] = [p for p in ev.positions]
            rec.log(f"{root}/{name}", rr.LineStrips3D([ev.positions]))
        elif isinstance(ev, LoopEdgeEvent):
            segs = self._loops.setdefault(ev.other, [])
            segs.append(np.stack([ev.a, ev.b]))
            lo, hi = sorted((self.agent, ev.other))
            rec.log(f"loops/{lo}_{hi}", rr.LineStrips3D(segs))

    @property
    def error(self) -> str | None:
        """The first logging failure, if any (logging goes on after one)."""
        return self._error


def check_view_flags(
    viewer: str | None, rrd: str | Path | None, addr: str | None, image_every: int
) -> bool:
    """Validate the CLI's viewer flags (InputError naming the flag); True when a view is asked.

    `--viewer rerun` streams to a running viewer (at --viewer-addr, or Rerun's
    default local address); `--rrd FILE` saves a recording instead."""
    if viewer is None and rrd is None:
        if addr is not None:
            raise InputError("--viewer-addr", "needs --viewer rerun")
        return False
    if viewer is not None and viewer not in VIEWERS:
        raise InputError("--viewer", f"unknown viewer {viewer!r} (known: {', '.join(VIEWERS)})")
    if rrd is not None and addr is not None:
        raise InputError("--rrd", "give --rrd FILE or --viewer-addr ADDR, not both")
    if image_every < 0:
        raise InputError("--viewer-images", "must be >= 0 frames")
    _import_rerun()
    return True


def open_view(
    viewer: str | None,
    agent: int,
    rrd: str | Path | None,
    addr: str | None,
    image_every: int = 10,
) -> LiveView | None:
    """A LiveView from the CLI flags (None when no viewer is asked for)."""
    if not check_view_flags(viewer, rrd, addr, image_every):
        return None
    return LiveView(agent, rrd=rrd, addr=addr, image_every=image_every)


def log_step(view: LiveView, frame, step, K: np.ndarray) -> None:
    """What one pipeline step shows: the camera, its images at the image rate, a new keyframe."""
    state = getattr(step, "track_state", None) or "ok"
    view.camera(step.index, step.pose, K, frame.rgb, frame.depth, state=state)
    if step.keyframe_id is not None:
        view.keyframe(step.index, step.keyframe_id, np.asarray(step.pose)[:3, 3])
