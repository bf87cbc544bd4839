"""Rendering metrics between predicted and GT frames: PSNR, SSIM, depth L1.

Folders are read in any of these layouts (files matched by name between
PRED and GT; a prediction written as png matches a GT jpg of the same stem):
- Replica: `results/frame*.jpg|png` colour and `results/depth*.png` depth;
- subfolders: `rgb/` (or `color/`, `image/`) and `depth/`;
- flat: colour images (png/jpg) and depth files named `depth*` side by side.
Depth is a 16-bit PNG in depth_scale units per metre (the folder's cam.json
`depth_scale` when it has one, else Replica's 6553.5, or what you pass), or
a `.npy` float array in metres. 0 (or non-finite) depth is invalid.

PSNR is 10 log10(1 / MSE) of RGB in [0, 1] per frame, averaged (inf for
identical frames); SSIM is Wang et al.'s (Gaussian window sigma 1.5, data
range 1, colour channels averaged; skimage); depth L1 is the mean |pred -
gt| over pixels with valid GT depth, in cm, averaged over frames.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mcnd.errors import InputError

RGB_EXT = (".jpg", ".jpeg", ".png")
DEPTH_EXT = (".png", ".npy")
DEFAULT_DEPTH_SCALE = 6553.5


@dataclass
class FrameFilesIndex:
    """Colour and depth files of a folder, by name stem."""

    root: Path
    rgb: dict[str, Path]
    depth: dict[str, Path]
    depth_scale: float


def index_folder(folder: str | Path, depth_scale: float | None = None) -> FrameFilesIndex:
    """Find the colour and depth files of a folder in any of the layouts of the module doc."""
    from mcnd.data.camera import find_camera_file, read_camera_file

    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(folder, "no such folder")
    base = folder / "results" if (folder / "results").is_dir() else folder
    rgb_dir = next((base / n for n in ("rgb", "color", "image") if (base / n).is_dir()), None)

    def files(d: Path, ext) -> list[Path]:
        return sorted(p for p in d.iterdir() if p.is_file() and p.suffix.lower() in ext)

    if rgb_dir is not None or (base / "depth").is_dir():
        rgb = files(rgb_dir, RGB_EXT) if rgb_dir else []
        depth = files(base / "depth", DEPTH_EXT) if (base / "depth").is_dir() else []
    else:
        all_files = files(base, RGB_EXT + DEPTH_EXT)
        depth = [p for p in all_files if p.name.lower().startswith("depth")]
        rgb = [p for p in all_files if p not in depth and p.suffix.lower() in RGB_EXT]
    if not rgb and not depth:
        raise InputError(folder, "no colour or depth images found (see `mcnd eval render --help`)")
    if depth_scale is None:
        cam = find_camera_file(folder)
        spec = read_camera_file(cam) if cam is not None else None
        depth_scale = spec.depth_scale if spec and spec.depth_scale else DEFAULT_DEPTH_SCALE
    if not depth_scale > 0:
        raise InputError("--depth-scale", f"must be positive, got {depth_scale}")

    def by_stem(ps: list[Path]) -> dict[str, Path]:
        out: dict[str, Path] = {}
        for p in ps:
            if p.stem in out:
                raise InputError(p, f"two files named {p.stem} (also {out[p.stem].name})")
            out[p.stem] = p
        return out

    return FrameFilesIndex(folder, by_stem(rgb), by_stem(depth), float(depth_scale))


def read_depth_any(path: Path, depth_scale: float) -> np.ndarray:
    """(H, W) float32 metres from a 16-bit png or a .npy; invalid -> 0."""
    from mcnd.data.files import read_depth

    if path.suffix.lower() == ".npy":
        try:
            d = np.load(path, allow_pickle=False)
        except (OSError, ValueError) as e:
            raise InputError(path, f"cannot read depth array ({e})") from None
        d = np.squeeze(d)
        if d.ndim != 2 or not np.issubdtype(d.dtype, np.number):
            raise InputError(path, f"depth array must be 2-D numbers, got {d.dtype} {d.shape}")
        d = d.astype(np.float32)
        return np.where(np.isfinite(d) & (d > 0), d, 0.0).astype(np.float32)
    return read_depth(path, depth_scale)


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    """PSNR (dB) of two uint8 (H, W, 3) images on [0, 1]; inf when identical."""
    mse = np.mean((a.astype(np.float64) / 255 - b.astype(np.float64) / 255) ** 2)
    return float("inf") if mse == 0 else float(10 * np.log10(1.0 / mse))


def ssim(a: np.ndarray, b: np.ndarray) -> float:
    """SSIM of two uint8 (H, W, 3) images (Gaussian sigma 1.5, data range 1)."""
    from skimage.metrics import structural_similarity

    return float(
        structural_similarity(
            a.astype(np.float64) / 255,
            b.astype(np.float64) / 255,
            channel_axis=2,
            data_range=1.0,
            gaussian_weights=True,
            sigma=1.5,
            use_sample_covariance=False,
        )
    )


def depth_l1_cm(pred: np.ndarray, gt: np.ndarray) -> float:
    """Mean |pred - gt| (cm) over pixels with valid GT depth; nan when there are none."""
    m = gt > 0
    return float(np.mean(np.abs(pred[m] - gt[m])) * 100) if m.any() else float("nan")


@dataclass
class RenderResult:
    """Means over matched frames; per-frame values in `frames`."""

    psnr_db: float | None
    ssim: float | None
    depth_l1_cm: float | None
    rgb_frames: int
    depth_frames: int
    frames: list[dict] = field(default_factory=list)

    def to_dict(self) -> dict:
        def fin(x):
            return None if x is None or not np.isfinite(x) else x

        return {
            "psnr_db": fin(self.psnr_db),
            "psnr_inf": self.psnr_db == float("inf"),
            "ssim": fin(self.ssim),
            "depth_l1_cm": fin(self.depth_l1_cm),
            "rgb_frames": self.rgb_frames,
            "depth_frames": self.depth_frames,
            "frames": [
                {k: fin(v) if isinstance(v, float) else v for k, v in f.items()}
                for f in self.frames
            ],
        }


def evaluate_render(
    pred_dir: str | Path,
    gt_dir: str | Path,
    depth_scale: float | None = None,
    pred_depth_scale: float | None = None,
) -> RenderResult:
    """PSNR / SSIM over colour frames and depth L1 over depth frames present in both folders."""
    from mcnd.data.files import read_rgb

    pred = index_folder(pred_dir, pred_depth_scale if pred_depth_scale else depth_scale)
    gt = index_folder(gt_dir, depth_scale)
    rgb_keys = sorted(set(pred.rgb) & set(gt.rgb))
    depth_keys = sorted(set(pred.depth) & set(gt.depth))
    if not rgb_keys and not depth_keys:
        raise InputError(pred.root, f"no file names in common with {gt.root}")
    frames: dict[str, dict] = {}
    ps, ss, ls = [], [], []
    for k in rgb_keys:
        a, b = read_rgb(pred.rgb[k]), read_rgb(gt.rgb[k])
        if a.shape != b.shape:
            raise InputError(pred.rgb[k], f"size {a.shape[:2]} differs from GT {b.shape[:2]}")
        p, s = psnr(a, b), ssim(a, b)
        ps.append(p)
        ss.append(s)
        frames.setdefault(k, {"name": k}).update(psnr_db=p, ssim=s)
    for k in depth_keys:
        a = read_depth_any(pred.depth[k], pred.depth_scale)
        b = read_depth_any(gt.depth[k], gt.depth_scale)
        if a.shape != b.shape:
            raise InputError(pred.depth[k], f"size {a.shape} differs from GT {b.shape}")
        d = depth_l1_cm(a, b)
        if np.isfinite(d):
            ls.append(d)
        frames.setdefault(k, {"name": k}).update(depth_l1_cm=d)
    return RenderResult(
        psnr_db=float(np.mean(ps)) if ps else None,
        ssim=float(np.mean(ss)) if ss else None,
        depth_l1_cm=float(np.mean(ls)) if ls else None,
        rgb_frames=len(rgb_keys),
        depth_frames=len(depth_keys),
        frames=[frames[k] for k in sorted(frames)],
    )
