"""Typed, versioned wire messages (see protocol/SPEC.md, "Messages").

Each message is a dataclass with a wire type name ``TYPE``, a ``CHANNEL``
(which sets its priority on a link: control > pose > loop > desc > weights >
stats) and an ``ARRAYS`` schema: for every array field the allowed dtypes
and shapes. A shape is a tuple of fixed ints and symbolic dimension names;
a name means the same length in every field of one message (``N`` keyframes
in ``kf_ids``, ``timestamps`` and ``poses``) and is bounded by ``DIMS``.
Nested records (``DeltaEntry``, ``PeerLink``, ``ChannelCount``) use the
same machinery without a type of their own. :mod:`protocol.codec` checks
all of this, then calls ``validate()`` for the checks a schema cannot say.

Poses are camera-to-world in the sender's submap frame, OpenCV axes, as
either ``(N, 4, 4)`` matrices or ``(N, 7)`` vectors ``[tx, ty, tz, qx, qy,
qz, qw]`` (float32 or float64); :func:`poses_as_matrices` reads both.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

from protocol.errors import ProtocolError

SCHEMA_VERSION = 2

#: Largest global descriptor, in bytes per keyframe.
MAX_DESCRIPTOR_BYTES = 1024


class Channel(enum.StrEnum):
    """What a message is for; sets its priority (lower value sends first)."""

    CONTROL = "control"
    POSE = "pose"
    LOOP = "loop"
    DESC = "desc"
    WEIGHTS = "weights"
    STATS = "stats"

    @property
    def priority(self) -> int:
        return _PRIORITY[self]


_PRIORITY = {c: i for i, c in enumerate(Channel)}


@dataclass(frozen=True)
class ArraySpec:
    """Allowed dtypes (numpy names) and shapes (alternatives) of one array field."""

    dtypes: tuple[str, ...]
    shapes: tuple[tuple[int | str, ...], ...]


class Record:
    """Base of everything the codec (de)serialises: dataclass fields + array schema."""

    ARRAYS: ClassVar[dict[str, ArraySpec]] = {}
    DIMS: ClassVar[dict[str, int]] = {}

    def validate(self) -> None:
        """Checks beyond the schema; raise ProtocolError. Arrays are already checked."""


class Message(Record):
    """A top-level message: has a wire type name and a channel."""

    TYPE: ClassVar[str] = ""
    CHANNEL: ClassVar[Channel] = Channel.CONTROL


_POSE = ArraySpec(("float32", "float64"), (("N", 4, 4), ("N", 7)))
_ONE_POSE = ArraySpec(("float32", "float64"), ((4, 4),))


def _check_poses(poses: np.ndarray, what: str) -> None:
    """Rigid 4x4 (last row 0 0 0 1, orthonormal rotation) or unit-quaternion 7-vectors."""
    p = np.asarray(poses, dtype=np.float64)
    if p.shape[-1] == 7:
        n = np.linalg.norm(p[..., 3:], axis=-1)
        if p.size and np.max(np.abs(n - 1.0)) > 1e-3:
            raise ProtocolError(f"{what}: quaternions are not unit length")
        return
    if not p.size:
        return
    if np.max(np.abs(p[..., 3, :] - np.array([0.0, 0.0, 0.0, 1.0]))) > 1e-6:
        raise ProtocolError(f"{what}: last row of a pose is not [0 0 0 1]")
    r = p[..., :3, :3]
    # Entries of a rotation are within [-1, 1]; checking that first keeps the
    # product below from overflowing (inf - inf = NaN would compare False).
    if np.max(np.abs(r)) > 1.0 + 1e-3:
        raise ProtocolError(f"{what}: rotation is not orthonormal")
    err = np.abs(np.swapaxes(r, -1, -2) @ r - np.eye(3))
    if not np.max(err) <= 1e-3:
        raise ProtocolError(f"{what}: rotation is not orthonormal")


def pose_to_vec7(T: np.ndarray) -> np.ndarray:
    """(..., 4, 4) rigid transforms -> (..., 7) float64 [tx, ty, tz, qx, qy, qz, qw]."""
    T = np.asarray(T, dtype=np.float64)
    R = T[..., :3, :3]
    tr = R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2]
    # Shepperd's method, vectorised: pick the largest of 4 candidate pivots.
    cand = np.stack(
        [tr, R[..., 0, 0] - R[..., 1, 1] - R[..., 2, 2], R[..., 1, 1] - R[..., 0, 0] - R[..., 2, 2],
         R[..., 2, 2] - R[..., 0, 0] - R[..., 1, 1]],
        axis=-1,
    )  # fmt: skip
    k = np.argmax(cand, axis=-1)
    s = np.sqrt(np.maximum(1.0 + np.take_along_axis(cand, k[..., None], -1)[..., 0], 1e-12)) * 2
    q = np.empty(T.shape[:-2] + (4,), dtype=np.float64)  # x y z w
    r = R
    w0 = [
        np.stack([r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0], r[..., 1, 0] - r[..., 0, 1], s * s / 4], -1),
        np.stack([s * s / 4, r[..., 0, 1] + r[..., 1, 0], r[..., 0, 2] + r[..., 2, 0], r[..., 2, 1] - r[..., 1, 2]], -1),
        np.stack([r[..., 0, 1] + r[..., 1, 0], s * s / 4, r[..., 1, 2] + r[..., 2, 1], r[..., 0, 2] - r[..., 2, 0]], -1),
        np.stack([r[..., 0, 2] + r[..., 2, 0], r[..., 1, 2] + r[..., 2, 1], s * s / 4, r[..., 1, 0] - r[..., 0, 1]], -1),
    ]  # fmt: skip
    for i in range(4):
        sel = k == i
        q[sel] = w0[i][sel] / s[sel][..., None]
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    q *= np.where(q[..., 3:] < 0, -1.0, 1.0)
    return np.concatenate([T[..., :3, 3], q], axis=-1)


def vec7_to_pose(v: np.ndarray) -> np.ndarray:
    """(..., 7) [tx, ty, tz, qx, qy, qz, qw] -> (..., 4, 4) float64 rigid transforms."""
    v = np.asarray(v, dtype=np.float64)
    q = v[..., 3:] / np.linalg.norm(v[..., 3:], axis=-1, keepdims=True)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    T = np.zeros(v.shape[:-1] + (4, 4), dtype=np.float64)
    T[..., 0, 0] = 1 - 2 * (y * y + z * z)
    T[..., 0, 1] = 2 * (x * y - z * w)
    T[..., 0, 2] = 2 * (x * z + y * w)
    T[..., 1, 0] = 2 * (x * y + z * w)
    T[..., 1, 1] = 1 - 2 * (x * x + z * z)
    T[..., 1, 2] = 2 * (y * z - x * w)
    T[..., 2, 0] = 2 * (x * z - y * w)
    T[..., 2, 1] = 2 * (y * z + x * w)
    T[..., 2, 2] = 1 - 2 * (x * x + y * y)
    T[..., :3, 3] = v[..., :3]
    T[..., 3, 3] = 1.0
    return T


def poses_as_matrices(poses: np.ndarray) -> np.ndarray:
    """(N, 4, 4) or (N, 7) poses of a message -> (N, 4, 4) float64."""
    p = np.asarray(poses)
    if p.shape[-1] == 7:
        return vec7_to_pose(p)
    return p.astype(np.float64)


# ---------------------------------------------------------------- control


@dataclass
class Hello(Message):
    """Agent info, sent once to each peer on join (and again on request).

    agent/swarm: who is talking; host, pid: where it runs; started_unix:
    process start (s since epoch); preset: the field preset (weights are
    only exchangeable between equal presets); map_version: current weights
    version; n_keyframes: keyframes so far; budget_Bps: the sender's
    default per-link budget; software: mcnd version string.
    """

    TYPE: ClassVar[str] = "hello"
    CHANNEL: ClassVar[Channel] = Channel.CONTROL

    agent: int
    swarm: str
    host: str = ""
    pid: int = 0
    started_unix: float = 0.0
    preset: str = ""
    map_version: int = 0
    n_keyframes: int = 0
    budget_Bps: float = 0.0
    software: str = ""


@dataclass
class SlamOver(Message):
    """The sender's SLAM is over: its field and keyframe poses are final.

    weights_version: the sender's final field version (0: none; nothing to pull);
    pose_version: the version of its last PoseUpdates (0: none sent); done: the
    sender holds the receiver's final weights and poses (as announced by the
    receiver's own SlamOver), has no loop exchange open with it and asks it for
    no more checks. Sent to each live peer when the sender's SLAM ends, again
    when `done` becomes true, and to a peer that joins later. Both ends done: the
    pair has nothing left to exchange (an agent may end its linger).
    """

    TYPE: ClassVar[str] = "slam_over"
    CHANNEL: ClassVar[Channel] = Channel.CONTROL

    weights_version: int = 0
    pose_version: int = 0
    done: bool = False

    def validate(self) -> None:
        if self.weights_version < 0 or self.pose_version < 0:
            raise ProtocolError("slam_over: versions must be >= 0")


# ---------------------------------------------------------------- desc / pose


@dataclass
class KeyframeDescriptors(Message):
    """A batch of N keyframes: ids, frame indices, timestamps, global descriptors, poses.

    kf_ids (N,) int64 keyframe ids of the sender; frame_indices (N,) int64;
    timestamps (N,) float64 s; descriptors (N, D) uint8 or float16 with at
    most 1024 bytes a row; poses (N, 4, 4) or (N, 7) camera-to-world in the
    sender's submap frame; method names the descriptor (e.g.
    ``vlad16x32-<codebook hash>``) so a receiver only compares like with like.
    """

    TYPE: ClassVar[str] = "kf_desc"
    CHANNEL: ClassVar[Channel] = Channel.DESC
    ARRAYS: ClassVar[dict[str, ArraySpec]] = {
        "kf_ids": ArraySpec(("int64",), (("N",),)),
        "frame_indices": ArraySpec(("int64",), (("N",),)),
        "timestamps": ArraySpec(("float64",), (("N",),)),
        "descriptors": ArraySpec(("uint8", "float16"), (("N", "D"),)),
        "poses": _POSE,
    }
    DIMS: ClassVar[dict[str, int]] = {"N": 4096, "D": MAX_DESCRIPTOR_BYTES}

    kf_ids: np.ndarray
    frame_indices: np.ndarray
    timestamps: np.ndarray
    descriptors: np.ndarray
    poses: np.ndarray
    method: str = ""

    def validate(self) -> None:
        if self.descriptors.shape[1] * self.descriptors.itemsize > MAX_DESCRIPTOR_BYTES:
            raise ProtocolError(f"descriptor rows exceed {MAX_DESCRIPTOR_BYTES} bytes")
        _check_poses(self.poses, "kf_desc.poses")


@dataclass
class PoseUpdates(Message):
    """Refined poses of N of the sender's keyframes after optimisation.

    version: the sender's pose-graph version (monotonic; a receiver ignores
    older ones); kf_ids (N,) int64; poses (N, 4, 4) or (N, 7).
    """

    TYPE: ClassVar[str] = "pose_upd"
    CHANNEL: ClassVar[Channel] = Channel.POSE
    ARRAYS: ClassVar[dict[str, ArraySpec]] = {
        "kf_ids": ArraySpec(("int64",), (("N",),)),
        "poses": _POSE,
    }
    DIMS: ClassVar[dict[str, int]] = {"N": 65536}

    version: int
    kf_ids: np.ndarray
    poses: np.ndarray

    def validate(self) -> None:
        _check_poses(self.poses, "pose_upd.poses")


# ---------------------------------------------------------------- loop


@dataclass
class LoopRequest(Message):
    """ "Your keyframe ``target_kf`` looks like my ``query_kf``: send me its check packet."

    request_id: chosen by the requester (unique per requester), echoed in the
    answers; a repeated request_id is a retry and gets the same packet again;
    score: the descriptor similarity that made it a candidate.
    """

    TYPE: ClassVar[str] = "loop_req"
    CHANNEL: ClassVar[Channel] = Channel.LOOP

    request_id: int
    query_kf: int
    target_kf: int
    score: float = 0.0


#: Largest coordinate of a check packet's int16-millimetre points (m).
CHECK_POINT_MAX_M = 32.767


@dataclass
class CheckPacket(Message):
    """What a geometric check of one keyframe needs (no images).

    request_id: of the LoopRequest answered; kf_id: the sender's keyframe;
    width, height: its image size; intrinsics (4,) float64 [fx, fy, cx, cy];
    pose (4, 4) camera-to-world in the sender's agent frame; keypoints (M, 2)
    float16 or float32 pixel (u, v); points (M, 3) int16 millimetres,
    camera-frame 3-D points of the keypoints from depth; features (M, F)
    uint8 local descriptors (SIFT, 64 values); cloud (P, 3) int16
    millimetres: camera-frame points on a grid of the depth, for ICP;
    normals (P, 3) int8: their unit normals times 127.
    """

    TYPE: ClassVar[str] = "check_pkt"
    CHANNEL: ClassVar[Channel] = Channel.LOOP
    ARRAYS: ClassVar[dict[str, ArraySpec]] = {
        "intrinsics": ArraySpec(("float64",), ((4,),)),
        "pose": _ONE_POSE,
        "keypoints": ArraySpec(("float16", "float32"), (("M", 2),)),
        "points": ArraySpec(("int16",), (("M", 3),)),
        "features": ArraySpec(("uint8",), (("M", "F"),)),
        "cloud": ArraySpec(("int16",), (("P", 3),)),
        "normals": ArraySpec(("int8",), (("P", 3),)),
    }
    DIMS: ClassVar[dict[str, int]] = {"M": 4096, "F": 128, "P": 4096}

    request_id: int
    kf_id: int
    width: int
    height: int
    intrinsics: np.ndarray
    pose: np.ndarray
    keypoints: np.ndarray
    points: np.ndarray
    features: np.ndarray
    cloud: np.ndarray
    normals: np.ndarray

    def validate(self) -> None:
        _check_poses(self.pose[None], "check_pkt.pose")
        if not (0 < self.width <= 65535 and 0 < self.height <= 65535):
            raise ProtocolError("check_pkt: bad image size")
        if not np.all(self.intrinsics[:2] > 0):
            raise ProtocolError("check_pkt: focal lengths must be positive")
        if self.points.size and np.any(self.points[:, 2] <= 0):
            raise ProtocolError("check_pkt: a keypoint is not in front of the camera")
        if self.normals.size and np.any(np.abs(self.normals.astype(np.int32)).sum(1) == 0):
            raise ProtocolError("check_pkt: a zero normal")


@dataclass
class AlignmentResult(Message):
    """Outcome of a geometric check between two keyframes of two agents.

    request_id: of the LoopRequest it answers (the sender's); src_kf: the
    sender's keyframe, dst_kf: the receiver's; transform (4, 4) float64
    T_dst_src maps points of the sender's agent frame into the receiver's;
    matches: putative feature matches, inliers and rmse_m: RANSAC support
    and residual (m) after refinement, icp_rmse_m and icp_fitness: of the
    point-to-plane refinement; accepted: whether the sender accepts it as an
    inter-agent loop (then the receiver holds the same edge); reason: why
    not. Acknowledged with a LoopAck.
    """

    TYPE: ClassVar[str] = "align_res"
    CHANNEL: ClassVar[Channel] = Channel.LOOP
    ARRAYS: ClassVar[dict[str, ArraySpec]] = {"transform": _ONE_POSE}

    request_id: int
    src_kf: int
    dst_kf: int
    transform: np.ndarray
    matches: int = 0
    inliers: int = 0
    rmse_m: float = 0.0
    icp_rmse_m: float = 0.0
    icp_fitness: float = 0.0
    accepted: bool = False
    reason: str = ""

    def validate(self) -> None:
        _check_poses(self.transform[None], "align_res.transform")
        if not (0 <= self.inliers <= self.matches or self.matches == 0 == self.inliers):
            raise ProtocolError("align_res: inliers must be within 0..matches")
        if self.rmse_m < 0 or self.icp_rmse_m < 0 or not 0 <= self.icp_fitness <= 1:
            raise ProtocolError("align_res: bad residual or fitness")


@dataclass
class LoopAck(Message):
    """ "I have your ``kind`` message ``request_id``" (kind: ``align_res``)."""

    TYPE: ClassVar[str] = "loop_ack"
    CHANNEL: ClassVar[Channel] = Channel.LOOP

    request_id: int
    kind: str

    def validate(self) -> None:
        if self.kind not in ("align_res",):
            raise ProtocolError(f"loop_ack: unknown kind {self.kind!r:.40}")


@dataclass
class FrameAnnouncement(Message):
    """Where the sender's frame sits, and every inter-agent edge it knows.

    version: monotonic per sender (ignore older); root: the agent whose frame
    is the global one; component: sorted agent ids sharing it; transform
    (4, 4) T(sender's frame -> global frame); E edges: edge_agents (E, 2)
    int64 (a, b), edge_kfs (E, 2) int64 (kf of a, kf of b), edge_T (E, 4, 4)
    float64 maps b's agent frame into a's, edge_inliers (E,) int64,
    edge_rmse (E,) float32 m.
    """

    TYPE: ClassVar[str] = "frame_ann"
    CHANNEL: ClassVar[Channel] = Channel.LOOP
    ARRAYS: ClassVar[dict[str, ArraySpec]] = {
        "transform": _ONE_POSE,
        "edge_agents": ArraySpec(("int64",), (("E", 2),)),
        "edge_kfs": ArraySpec(("int64",), (("E", 2),)),
        "edge_T": ArraySpec(("float64",), (("E", 4, 4),)),
        "edge_inliers": ArraySpec(("int64",), (("E",),)),
        "edge_rmse": ArraySpec(("float32",), (("E",),)),
    }
    DIMS: ClassVar[dict[str, int]] = {"E": 4096}

    version: int
    root: int
    component: list[int]
    transform: np.ndarray
    edge_agents: np.ndarray
    edge_kfs: np.ndarray
    edge_T: np.ndarray
    edge_inliers: np.ndarray
    edge_rmse: np.ndarray

    def validate(self) -> None:
        _check_poses(self.transform[None], "frame_ann.transform")
        _check_poses(self.edge_T, "frame_ann.edge_T")
        if sorted(set(self.component)) != list(self.component) or self.root not in self.component:
            raise ProtocolError("frame_ann: component must be sorted, unique, with the root")
        if self.root != min(self.component):
            raise ProtocolError("frame_ann: the root must be the lowest agent id")
        if self.edge_agents.size and np.any(self.edge_agents[:, 0] == self.edge_agents[:, 1]):
            raise ProtocolError("frame_ann: an edge from an agent to itself")
        if np.any(self.edge_inliers < 0) or np.any(self.edge_rmse < 0):
            raise ProtocolError("frame_ann: negative inliers or residual")


# ---------------------------------------------------------------- weights


@dataclass
class WeightsFull(Message):
    """A full snapshot of the sender's field weights at ``version``.

    tensors: parameter name -> float32 (or float16) array, any shape up to
    4 dimensions. Sent when the asking peer holds nothing (``since=0``) or a
    version the sender no longer knows.
    """

    TYPE: ClassVar[str] = "weights_full"
    CHANNEL: ClassVar[Channel] = Channel.WEIGHTS
    #: spec applied to every value of ``tensors``
    TENSOR: ClassVar[ArraySpec] = ArraySpec(
        ("float32", "float16"), ((), ("*",), ("*", "*"), ("*", "*", "*"), ("*", "*", "*", "*"))
    )

    version: int
    tensors: dict[str, np.ndarray] = field(default_factory=dict)

    def validate(self) -> None:
        if self.version < 1:
            raise ProtocolError("weights_full: version must be >= 1")


@dataclass
class DeltaEntry(Record):
    """The change of one tensor, quantised blockwise (see protocol/deltas.py).

    The tensor (float32, ``shape``) is viewed as rows of ``row_len`` values;
    only the selected rows travel. rows_kind: ``all`` (rows empty),
    ``index`` (rows: uint32 sorted row indices) or ``mask`` (rows: uint8
    ``np.packbits`` of a per-row bit mask). values: the K selected rows
    flattened, int8 or float16, each block of ``block`` values (of the
    WeightsDelta) scaled by its entry of scales (float32): delta = value *
    scale / 127 for int8, value * scale for float16.
    """

    ARRAYS: ClassVar[dict[str, ArraySpec]] = {
        "rows": ArraySpec(("uint8", "uint32"), (("R",),)),
        "scales": ArraySpec(("float32",), (("S",),)),
        "values": ArraySpec(("int8", "float16"), (("V",),)),
    }

    name: str
    shape: list[int]
    row_len: int
    rows_kind: str
    rows: np.ndarray
    scales: np.ndarray
    values: np.ndarray

    @property
    def n_rows(self) -> int:
        """Rows of the whole tensor."""
        return math.prod(self.shape) // self.row_len

    def selected_rows(self) -> np.ndarray:
        """(K,) int64 indices of the rows whose change travels."""
        if self.rows_kind == "all":
            return np.arange(self.n_rows, dtype=np.int64)
        if self.rows_kind == "index":
            return self.rows.astype(np.int64)
        bits = np.unpackbits(self.rows, count=self.n_rows)
        return np.flatnonzero(bits).astype(np.int64)

    def validate(self) -> None:
        if len(self.shape) > 4 or any(s < 0 or s > 2**31 for s in self.shape):
            raise ProtocolError(f"delta {self.name!r}: bad shape {self.shape}")
        total = math.prod(self.shape)
        if self.row_len < 1 or total % self.row_len:
            raise ProtocolError(
                f"delta {self.name!r}: row_len {self.row_len} vs shape {self.shape}"
            )
        n_rows = total // self.row_len
        if self.rows_kind == "all":
            if self.rows.size:
                raise ProtocolError(f"delta {self.name!r}: rows given with rows_kind all")
            k = n_rows
        elif self.rows_kind == "index":
            if self.rows.dtype != np.uint32:
                raise ProtocolError(f"delta {self.name!r}: row index must be uint32")
            r = self.rows.astype(np.int64)
            if r.size and (r[-1] >= n_rows or np.any(np.diff(r) <= 0)):
                raise ProtocolError(f"delta {self.name!r}: row index unsorted or out of range")
            k = r.size
        elif self.rows_kind == "mask":
            if self.rows.dtype != np.uint8 or self.rows.size != (n_rows + 7) // 8:
                raise ProtocolError(f"delta {self.name!r}: row mask has the wrong size")
            k = int(np.unpackbits(self.rows, count=n_rows).sum())
        else:
            raise ProtocolError(f"delta {self.name!r}: unknown rows_kind {self.rows_kind!r}")
        if self.values.size != k * self.row_len:
            raise ProtocolError(f"delta {self.name!r}: {self.values.size} values for {k} rows")


@dataclass
class WeightsDelta(Message):
    """The change of the sender's weights from ``base_version`` to ``version``.

    Applies only to a receiver holding exactly ``base_version`` (as the
    sender reconstructs it); entries: one per tensor that changed, in the
    order of the snapshot; block: values per quantisation scale. An empty
    entries list with base_version == version means "nothing new".
    """

    TYPE: ClassVar[str] = "weights_delta"
    CHANNEL: ClassVar[Channel] = Channel.WEIGHTS

    base_version: int
    version: int
    block: int
    entries: list[DeltaEntry] = field(default_factory=list)

    def validate(self) -> None:
        if not (1 <= self.base_version <= self.version):
            raise ProtocolError("weights_delta: need 1 <= base_version <= version")
        if not 1 <= self.block <= 1 << 20:
            raise ProtocolError(f"weights_delta: bad block {self.block}")
        names = [e.name for e in self.entries]
        if len(set(names)) != len(names):
            raise ProtocolError("weights_delta: repeated tensor name")
        for e in self.entries:
            if e.scales.size != -(-e.values.size // self.block):
                raise ProtocolError(f"delta {e.name!r}: scales do not match blocks")


# ---------------------------------------------------------------- stats


@dataclass
class ChannelCount(Record):
    """Bytes and messages of one channel of one link."""

    channel: str
    sent_bytes: int = 0
    sent_msgs: int = 0
    recv_bytes: int = 0
    recv_msgs: int = 0


@dataclass
class PeerLink(Record):
    """One link's counters (the daemon's links.json entry for one peer)."""

    peer: int
    budget_Bps: float = 0.0
    burst_bytes: float = 0.0
    sent_bytes: int = 0
    recv_bytes: int = 0
    deferred_bytes: int = 0
    dropped_msgs: int = 0
    channels: list[ChannelCount] = field(default_factory=list)


@dataclass
class LinkStats(Message):
    """An agent's link report and progress, published at low rate on its stats key.

    t_s: seconds since the agent started; links: one per peer; then where its SLAM is.
    """

    TYPE: ClassVar[str] = "link_stats"
    CHANNEL: ClassVar[Channel] = Channel.STATS

    agent: int
    t_s: float
    links: list[PeerLink] = field(default_factory=list)
    # the agent's progress, for `mcnd status --watch`
    state: str = ""  # starting, waiting, running, lingering, stopping, done, failed
    frame: int = 0  # frames done
    n_frames: int = 0  # frames in its sequence
    keyframes: int = 0
    fps: float = 0.0  # frames a second since SLAM started
    tracking: str = ""  # the last frame's tracking state: ok, weak or lost
    component: list[int] = field(default_factory=list)  # agents sharing its global frame


#: Wire type name -> message class.
MESSAGE_TYPES: dict[str, type[Message]] = {
    c.TYPE: c
    for c in (
        Hello,
        SlamOver,
        KeyframeDescriptors,
        PoseUpdates,
        LoopRequest,
        CheckPacket,
        AlignmentResult,
        LoopAck,
        FrameAnnouncement,
        WeightsFull,
        WeightsDelta,
        LinkStats,
    )
}
