"""The hybrid field of one submap (tri-plane + hash grid + one-blob -> SDF, RGB),
and the chain of submaps that blends world queries across overlapping boxes.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Collection
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from mcnd.config import FieldConfig
from mcnd.errors import InputError
from mcnd.field.bounds import Box, blend_from_depths, depths_inside
from mcnd.field.decoders import ColorDecoder, GeometryDecoder
from mcnd.field.hashgrid import HashGrid
from mcnd.field.oneblob import oneblob
from mcnd.field.triplane import TriPlane


@dataclass
class FieldOutput:
    """sdf: (N,) in truncation units (tanh, +1 = free); rgb: (N, 3) in [0, 1] or None."""

    sdf: torch.Tensor
    rgb: torch.Tensor | None


class HybridField(nn.Module):
    """SDF + colour over normalised coordinates [-1, 1]^3 of one box.

    Encodings (each can be switched off): tri-planes (geometry, colour),
    hash grids (geometry, colour), one-blob. Geometry decoder on [blob,
    tri geo, grid geo] -> sdf, z; colour decoder on [blob, z, tri colour,
    tri geo, grid colour, grid geo] -> rgb. Initialised from `generator` (None: torch's
    global RNG).
    """

    def __init__(
        self,
        extent_m: np.ndarray,
        *,
        use_triplane: bool,
        use_hashgrid: bool,
        use_oneblob: bool,
        triplane_cell_m: float,
        triplane_channels: int,
        hash_levels: int,
        hash_log2_size: int,
        hash_features: int,
        hash_base_res: int,
        hash_finest_m: float,
        hash_color_levels: int,
        hash_color_log2_size: int,
        oneblob_bins: int,
        hidden: int,
        feature_dim: int,
        naive_hash: bool = False,
        generator: torch.Generator | None = None,
    ):
        super().__init__()
        if not (use_triplane or use_hashgrid or use_oneblob):
            raise InputError("field", "at least one of use_triplane/use_hashgrid/use_oneblob")
        ext = np.asarray(extent_m, float)
        self.bins = oneblob_bins if use_oneblob else 0
        blob = 3 * self.bins
        self.tri_geo = self.tri_col = self.grid_geo = self.grid_col = None
        tri = grid_g = grid_c = 0
        if use_triplane:
            res = tuple(int(math.ceil(e / triplane_cell_m)) + 1 for e in ext)
            self.tri_geo = TriPlane(res, triplane_channels, generator=generator)
            self.tri_col = TriPlane(res, triplane_channels, generator=generator)
            tri = triplane_channels
        if use_hashgrid:
            finest = int(math.ceil(ext.max() / hash_finest_m))
            self.grid_geo = HashGrid(
                hash_levels,
                hash_log2_size,
                hash_features,
                hash_base_res,
                finest,
                naive_hash,
                generator,
            )
            grid_g = self.grid_geo.out_dim
            if hash_color_levels > 0:
                self.grid_col = HashGrid(
                    hash_color_levels,
                    hash_color_log2_size,
                    hash_features,
                    hash_base_res,
                    finest,
                    naive_hash,
                    generator,
                )
                grid_c = self.grid_col.out_dim
        self.geo = GeometryDecoder(blob + tri + grid_g, hidden, feature_dim, generator)
        self.col = ColorDecoder(blob + feature_dim + 2 * tri + grid_c + grid_g, hidden, generator)

    def _geometry(self, xn: torch.Tensor):
        """sdf (N,), z (N, feature_dim), blob (N, 3 bins) or None, geo (N, tri + grid):
        the geometry decoder's input is [blob, geo] (blob has no parameters)."""
        blob = oneblob(xn, self.bins) if self.bins else None
        geo_feats = []
        if self.tri_geo is not None:
            geo_feats.append(self.tri_geo(xn))
        if self.grid_geo is not None:
            geo_feats.append(self.grid_geo(xn))
        if not geo_feats:  # one-blob alone
            geo = xn.new_zeros(xn.shape[0], 0)
        else:
            geo = geo_feats[0] if len(geo_feats) == 1 else torch.cat(geo_feats, -1)
        sdf, z = self.geo(blob, geo)
        return sdf, z, blob, geo

    def sdf(self, xn: torch.Tensor) -> torch.Tensor:
        """(N, 3) normalised -> (N,) sdf in truncation units."""
        return self._geometry(xn)[0]

    def encoding_parameters(self) -> list[nn.Parameter]:
        """The spatial parameters (tri-plane cells, hash-grid entries): a point moves only
        those near it, unlike the decoders, which every point of the field shares."""
        return [p for n, p in self.named_parameters() if n.startswith(("tri_", "grid_"))]

    def decoder_parameters(self) -> list[nn.Parameter]:
        """The geometry and colour MLPs."""
        return [p for n, p in self.named_parameters() if n.startswith(("geo.", "col."))]

    def forward(
        self, xn: torch.Tensor, with_color: bool = True, color_mask: torch.Tensor | None = None
    ) -> FieldOutput:
        """(N, 3) normalised -> FieldOutput.

        color_mask: (N,) bool; colour is decoded only there (0 elsewhere), which
        saves the colour encodings on samples that carry no rendering weight.
        """
        sdf, z, blob, geo = self._geometry(xn)
        if not with_color:
            return FieldOutput(sdf, None)
        if color_mask is not None:  # colour only where the mask says
            # one nonzero and row gathers (index_select; its backward an index_add), not a
            # boolean index per tensor (a nonzero each, and index_put in the backward): the
            # same values, ~2x faster on the CPU
            rows = color_mask.nonzero()[:, 0]
            xc = xn.index_select(0, rows)
            z, geo = z.index_select(0, rows), geo.index_select(0, rows)
            blob = blob.index_select(0, rows) if blob is not None else None
        else:
            xc = xn
        rest = [z]  # the colour decoder's input: [blob, z, tri colour, grid colour, geo]
        if self.tri_col is not None:
            rest.append(self.tri_col(xc))
        if self.grid_col is not None:
            rest.append(self.grid_col(xc))
        rgb = self.col(blob, torch.cat(rest + [geo], -1))
        if color_mask is not None:
            full = torch.zeros(xn.shape[0], 3, dtype=rgb.dtype, device=rgb.device)
            rgb = full.index_copy(0, rows, rgb)
        return FieldOutput(sdf, rgb)


def make_field(cfg: FieldConfig, box: Box, naive_hash: bool = False, seed: int = 0) -> HybridField:
    """A HybridField for `box` from the field config section, initialised from a generator
    of its own seeded with `seed` (torch's global RNG is not drawn: building a field, e.g.
    a peer's that load_state then overwrites, moves nothing else). Same seed, same field."""
    return HybridField(
        box.extent,
        use_triplane=cfg.use_triplane,
        use_hashgrid=cfg.use_hashgrid,
        use_oneblob=cfg.use_oneblob,
        triplane_cell_m=cfg.triplane_cell_m,
        triplane_channels=cfg.triplane_channels,
        hash_levels=cfg.hash_levels,
        hash_log2_size=cfg.hash_log2_size,
        hash_features=cfg.hash_features,
        hash_base_res=cfg.hash_base_res,
        hash_finest_m=cfg.hash_finest_m,
        hash_color_levels=cfg.hash_color_levels,
        hash_color_log2_size=cfg.hash_color_log2_size,
        oneblob_bins=cfg.oneblob_bins,
        hidden=cfg.hidden,
        feature_dim=cfg.feature_dim,
        naive_hash=naive_hash,
        generator=torch.Generator().manual_seed(seed),
    )


def _grad_if(enabled: bool):
    """Autograd as it is where `enabled`, else off (a frozen submap's query)."""
    return contextlib.nullcontext() if enabled else torch.no_grad()


class SubmapChain(nn.Module):
    """Submaps (box + field) in world metres; a world query blends every submap whose box
    holds the point, with weights falling to zero over `blend_m` at each box's faces."""

    def __init__(self, cfg: FieldConfig, device: torch.device | str = "cpu"):
        super().__init__()
        self.cfg = cfg
        self.device = torch.device(device)
        self.blend_m = max(cfg.submap_overlap_m / 2, 1e-3)
        self.boxes: list[Box] = []
        self.fields = nn.ModuleList()

    def add(self, box: Box) -> int:
        """Start a new submap on `box`; returns its index k (its field seeded with k)."""
        k = len(self.boxes)
        self.boxes.append(box)
        self.fields.append(make_field(self.cfg, box, seed=k).to(self.device))
        return k

    def replace_box(self, k: int, box: Box) -> None:
        """Give submap k a new box and a fresh field (only sensible before it is trained)."""
        self.boxes[k] = box
        self.fields[k] = make_field(self.cfg, box, seed=k).to(self.device)

    def __len__(self) -> int:
        return len(self.boxes)

    def touched(self, x: torch.Tensor) -> list[int]:
        """Indices of the submaps whose boxes hold any of the (N, 3) world points."""
        return [k for k, b in enumerate(self.boxes) if bool((b.depth_inside(x) >= 0).any())]

    def query(
        self,
        x: torch.Tensor,
        submap: int | None = None,
        with_color: bool = True,
        color_mask: torch.Tensor | None = None,
        train: Collection[int] | None = None,
        within: Collection[int] | None = None,
    ):
        """(N, 3) world -> FieldOutput; `submap` forces one submap, else blend.

        Points outside every box get sdf = +1 (free space), rgb 0. With `train`, only
        those submaps take part in autograd; the others are evaluated as constants. With
        `within`, only those submaps are consulted: a point in none of them is free space,
        a point in several blends theirs alone.
        """
        if submap is not None:
            return self._query_one(submap, x, with_color, color_mask)
        if within is not None and not set(within) & set(range(len(self.boxes))):
            N = x.shape[0]
            rgb = torch.zeros(N, 3, dtype=x.dtype, device=x.device) if with_color else None
            return FieldOutput(torch.ones(N, dtype=x.dtype, device=x.device), rgb)
        if len(self.boxes) == 1:
            with _grad_if(train is None or 0 in train):
                return self._query_one(0, x, with_color, color_mask)
        # weights of only the boxes that hold any of the points (the others' are 0): with
        # many submaps most boxes hold none of a batch (16 boxes along a corridor: 10 % of
        # a run's time went to weighing all of them at every point)
        ks = list(range(len(self.boxes))) if within is None else sorted(set(within))
        depth = depths_inside([self.boxes[k] for k in ks], x)  # (len(ks), N)
        near_j = (depth >= 0).any(1).nonzero()[:, 0]
        near = torch.as_tensor(ks, dtype=torch.int64)[near_j]
        depth = depth[near_j]
        w = blend_from_depths(depth, self.blend_m)  # (len(near), N)
        N = x.shape[0]
        sdf = torch.zeros(N, dtype=x.dtype, device=x.device)
        rgb = torch.zeros(N, 3, dtype=x.dtype, device=x.device) if with_color else None
        for j, k in enumerate(near.tolist()):
            m = w[j] > 0
            idx = m.nonzero()[:, 0]
            if idx.numel() == 0:
                continue
            cm = color_mask[idx] if color_mask is not None else None
            with _grad_if(train is None or k in train):
                out = self._query_one(k, x[idx], with_color, cm)
            wk = w[j, idx]
            sdf = sdf.index_add(0, idx, wk * out.sdf)
            if with_color:
                rgb = rgb.index_add(0, idx, wk[:, None] * out.rgb)
        sdf = torch.where(w.sum(0) > 0, sdf, torch.ones_like(sdf))
        return FieldOutput(sdf, rgb)

    def _query_one(
        self, k: int, x: torch.Tensor, with_color: bool, color_mask: torch.Tensor | None = None
    ) -> FieldOutput:
        xn = self.boxes[k].normalize(x)
        inside = (xn.abs() <= 1).all(-1)
        out = self.fields[k](xn.clamp(-1, 1), with_color, color_mask)
        sdf = torch.where(inside, out.sdf, torch.ones_like(out.sdf))
        return FieldOutput(sdf, out.rgb)

    def state(self) -> dict[str, np.ndarray]:
        """All parameters as named float32 arrays (submap<k>.<param>), plus boxes."""
        out: dict[str, np.ndarray] = {}
        for k, (box, f) in enumerate(zip(self.boxes, self.fields, strict=True)):
            out[f"submap{k}.box"] = np.asarray(box.to_list(), np.float32)
            for name, p in f.state_dict().items():
                out[f"submap{k}.{name}"] = p.detach().cpu().float().numpy().copy()
        return out

    @staticmethod
    def state_submaps(state: dict[str, np.ndarray]) -> list[int]:
        """The submap indices a `state` dict holds (its keys ``submap<k>.<name>``), sorted."""
        return sorted({int(n.split(".")[0][6:]) for n in state if n.startswith("submap")})

    def load_state(self, state: dict[str, np.ndarray], share: bool = False) -> None:
        """Inverse of `state`: rebuild submaps from their boxes, then load parameters.

        The submaps are new modules each call, so the parameter tensors of an earlier load
        are never written to. share: on a CPU chain, each parameter that is a C-contiguous
        writable float32 array of its shape becomes a view of that array (no copy; the
        caller must not write to the arrays while the chain is in use: a peer's received
        weights, which protocol.deltas.apply never changes in place); the others are
        copied, as without share."""
        self.boxes, self.fields = [], nn.ModuleList()
        for k in self.state_submaps(state):
            b = state[f"submap{k}.box"].astype(np.float64)
            self.add(Box(b[:3], b[3:]))
            sd = {
                n.split(".", 1)[1]: v
                for n, v in state.items()
                if n.startswith(f"submap{k}.") and not n.endswith(".box")
            }
            f = self.fields[k]
            if share and self.device.type == "cpu":
                own = f.state_dict()
                alias = {
                    n: torch.from_numpy(v)
                    for n, v in sd.items()
                    if n in own and _shareable(v, own[n])
                }
                if len(alias) == len(sd) == len(own):
                    f.load_state_dict(alias, assign=True)
                    continue
            f.load_state_dict({n: torch.from_numpy(np.asarray(v)) for n, v in sd.items()})

    def size_bytes(self) -> int:
        return sum(p.numel() * p.element_size() for p in self.parameters())


def _shareable(v, like: torch.Tensor) -> bool:
    """Whether array v can back a parameter shaped and typed as `like` without a copy."""
    return (
        isinstance(v, np.ndarray)
        and v.dtype == np.float32
        and like.dtype == torch.float32
        and tuple(v.shape) == tuple(like.shape)
        and v.flags.c_contiguous
        and v.flags.writeable
    )
