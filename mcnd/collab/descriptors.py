"""Learning-free global image descriptors of keyframes (at most 1 KB each).

VLAD over dense local features, made without pretrained data:

1. the image is resized to 160 px wide (aspect kept) and, for a second
   scale, halved again;
2. local features on a grid (16 px patches, 8 px stride, both scales): a
   4 x 4-cell, 8-orientation gradient histogram (SIFT-like, 128-d, square
   root of the contrast-normalised histogram, so flat patches stay near
   zero), projected by PCA to 29 dims, plus the patch's mean opponent
   colour (3 dims);
3. VLAD with a 16-word codebook: residuals to the nearest word summed per
   word, signed square root (power normalisation), L2 per word (intra
   normalisation), L2 overall: 16 x 32 = 512 values;
4. quantised to int8 (scaled by the largest magnitude; cosine similarity
   does not need the scale) stored as uint8 = int8 + 128: 512 bytes.

The PCA basis and codebook come from k-means on features of procedurally
generated textures (sinusoid sums, stripes, checkers, value noise, shaded
boxes and edges) made with a fixed seed. Building them takes 1.5-3 s of CPU
(textures, features, PCA, k-means), so the model is cached under
$MCND_CACHE/descriptors (default ~/.cache/mcnd), keyed by this module's
source, the model's parameters and the numpy and OpenCV versions: a process
loads what an earlier one built (the same arrays to the bit) or builds and
stores it. :attr:`VladDescriptor.name` carries a hash of the codebook so two
agents compare descriptors only if their codebooks agree bit for bit.

    model = VladDescriptor()          # or default_model()
    d = model.describe(rgb)           # (512,) uint8
    s = similarity(d, other)          # cosine in [-1, 1]
"""

from __future__ import annotations

import functools
import hashlib
import logging
import zipfile
from pathlib import Path

import cv2
import numpy as np

log = logging.getLogger("mcnd.descriptors")

WIDTH = 160
CELL = 4  # px per histogram cell
PATCH_CELLS = 4  # cells per patch side (16 px)
STRIDE_CELLS = 2  # patch stride in cells (8 px)
N_ORIENT = 8
GRAD_DIM = PATCH_CELLS * PATCH_CELLS * N_ORIENT  # 128


def _opponent(rgb: np.ndarray) -> np.ndarray:
    """(H, W, 3) float [0, 1] -> (H, W, 3) opponent colour: (R-G), (R+G-2B), intensity - 0.5."""
    r, g, b = rgb[..., 0], rgb[..., 1], rgb[..., 2]
    return np.stack(
        [(r - g) / np.sqrt(2), (r + g - 2 * b) / np.sqrt(6), (r + g + b) / 3 - 0.5], axis=-1
    )


def _orientation_cells(gray: np.ndarray) -> np.ndarray:
    """(H, W) float gray -> (H // CELL, W // CELL, N_ORIENT) gradient-magnitude histograms."""
    gx = cv2.Sobel(gray, cv2.CV_32F, 1, 0, ksize=3) / 8
    gy = cv2.Sobel(gray, cv2.CV_32F, 0, 1, ksize=3) / 8
    mag = np.sqrt(gx * gx + gy * gy)
    ang = (np.arctan2(gy, gx) % (2 * np.pi)) / (2 * np.pi) * N_ORIENT  # [0, N)
    lo = np.floor(ang).astype(np.int64) % N_ORIENT
    frac = (ang - np.floor(ang)).astype(np.float32)
    hc, wc = gray.shape[0] // CELL, gray.shape[1] // CELL
    hi = (lo + 1) % N_ORIENT
    w_lo, w_hi = mag * (1 - frac), mag * frac
    chans = np.stack(
        [np.where(lo == b, w_lo, 0) + np.where(hi == b, w_hi, 0) for b in range(N_ORIENT)], axis=-1
    )[: hc * CELL, : wc * CELL]
    return chans.reshape(hc, CELL, wc, CELL, N_ORIENT).sum(axis=(1, 3))


def local_features(rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Dense local features of one image at two scales.

    rgb: (H, W, 3) uint8. Returns (P, 128) float32 gradient descriptors
    (square-rooted, contrast normalised) and (P, 3) float32 mean opponent
    colours of the same P patches.
    """
    if rgb.ndim != 3 or rgb.shape[2] != 3 or min(rgb.shape[:2]) < 8:
        raise ValueError(f"expected an (H, W, 3) image, got shape {rgb.shape}")
    h = max(int(round(rgb.shape[0] * WIDTH / rgb.shape[1])), 2 * PATCH_CELLS * CELL)
    img = cv2.resize(rgb, (WIDTH, h), interpolation=cv2.INTER_AREA).astype(np.float32) / 255
    grads, cols = [], []
    for _scale in range(2):
        gray = img.mean(axis=2)
        cells = _orientation_cells(gray)
        opp = _opponent(img)
        hc, wc = cells.shape[:2]
        opp_cells = opp[: hc * CELL, : wc * CELL].reshape(hc, CELL, wc, CELL, 3).mean(axis=(1, 3))
        ys = np.arange(0, hc - PATCH_CELLS + 1, STRIDE_CELLS)
        xs = np.arange(0, wc - PATCH_CELLS + 1, STRIDE_CELLS)
        if len(ys) and len(xs):
            oy, ox = np.meshgrid(np.arange(PATCH_CELLS), np.arange(PATCH_CELLS), indexing="ij")
            py, px = np.meshgrid(ys, xs, indexing="ij")
            iy = py.reshape(-1, 1, 1) + oy[None]
            ix = px.reshape(-1, 1, 1) + ox[None]
            g = cells[iy, ix].reshape(-1, GRAD_DIM)  # (P, 128)
            # contrast normalisation with a floor: flat patches keep a small norm
            g = np.sqrt(g / (g.sum(axis=1, keepdims=True) + 0.5))
            grads.append(g)
            cols.append(opp_cells[iy, ix].reshape(-1, PATCH_CELLS * PATCH_CELLS, 3).mean(axis=1))
        img = cv2.resize(img, (img.shape[1] // 2, img.shape[0] // 2), interpolation=cv2.INTER_AREA)
        if min(img.shape[:2]) < PATCH_CELLS * CELL:
            break
    return np.concatenate(grads).astype(np.float32), np.concatenate(cols).astype(np.float32)


def procedural_textures(
    n: int, seed: int, height: int = 120, width: int = WIDTH
) -> list[np.ndarray]:
    """n (height, width, 3) uint8 images of procedural indoor-like textures (fixed seed).

    Each is a shaded background of sinusoid sums (noise, stripes or
    checkers) with a few boxes and discs of other textures pasted on, so
    the features see both texture and object edges.
    """
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float32) / np.float32(width)

    def texture() -> np.ndarray:
        base = rng.uniform(0.15, 0.85, 3)
        out = np.broadcast_to(base.astype(np.float32), (height, width, 3)).copy()
        style = rng.integers(0, 4)
        waves = []
        if style == 1:  # stripes
            th, lam = rng.uniform(0, np.pi), rng.uniform(0.02, 0.15)
            waves += [(th, lam / m, 0.25 / m) for m in (1, 3, 5)]
        elif style == 2:  # checkers
            lam = rng.uniform(0.04, 0.2)
            waves += [(0.0, lam, 0.2), (np.pi / 2, lam, 0.2)]
        elif style == 3:  # flat-ish wall
            waves += [(rng.uniform(0, np.pi), rng.uniform(0.3, 1.0), 0.05)]
        for _ in range(6 if style != 3 else 2):
            waves.append(
                (
                    rng.uniform(0, 2 * np.pi),
                    np.exp(rng.uniform(np.log(0.01), np.log(0.5))),
                    rng.uniform(0.02, 0.12),
                )
            )
        for th, lam, amp in waves:
            ph = rng.uniform(0, 2 * np.pi)
            s = np.sin(
                np.float32(2 * np.pi / lam)
                * (np.float32(np.cos(th)) * xx + np.float32(np.sin(th)) * yy)
                + np.float32(ph)
            )
            out += (
                np.float32(amp)
                * s[..., None]
                * (0.6 + 0.4 * rng.uniform(-1, 1, 3)).astype(np.float32)
            )
        if style == 2:
            out = np.where(out.mean(axis=2, keepdims=True) > base.mean(), out + 0.1, out - 0.1)
        return out

    images = []
    for _ in range(n):
        img = texture()
        for _ in range(rng.integers(1, 5)):
            patch = texture()
            x0, y0 = rng.uniform(0, 0.9 * width), rng.uniform(0, 0.9 * height)
            w, h = rng.uniform(0.1, 0.6) * width, rng.uniform(0.1, 0.6) * height
            if rng.uniform() < 0.7:
                m = (
                    (xx * width >= x0)
                    & (xx * width < x0 + w)
                    & (yy * width >= y0)
                    & (yy * width < y0 + h)
                )
            else:
                m = (xx * width - x0) ** 2 + (yy * width - y0) ** 2 < (0.5 * w) ** 2
            img = np.where(m[..., None], patch, img)
        shade = 0.6 + 0.4 * (rng.uniform() * xx + rng.uniform() * yy) / 1.0
        img = img * shade[..., None] + rng.normal(0, 0.01, img.shape)
        images.append(np.clip(np.round(img * 255), 0, 255).astype(np.uint8))
    return images


def _kmeans(x: np.ndarray, k: int, iters: int, rng: np.random.Generator) -> np.ndarray:
    """(N, D) float64 -> (k, D) centres: k-means++ seeding, then Lloyd iterations."""
    centres = [x[rng.integers(len(x))]]
    d2 = ((x - centres[0]) ** 2).sum(1)
    for _ in range(1, k):
        c = x[rng.choice(len(x), p=d2 / d2.sum())]
        centres.append(c)
        d2 = np.minimum(d2, ((x - c) ** 2).sum(1))
    c = np.array(centres)
    for _ in range(iters):
        assign = _nearest(x, c)
        for j in range(k):
            members = x[assign == j]
            if len(members):
                c[j] = members.mean(0)
    return c


def _cache_path(words: int, pca_dim: int, colour_weight: float, seed: int, n: int) -> Path:
    """The cache file of a model: keyed by this module's source (the training code), the
    parameters and the numpy / OpenCV versions (whose arithmetic it runs)."""
    from mcnd.fileio import cache_root

    h = hashlib.sha256(Path(__file__).read_bytes())
    h.update(repr((words, pca_dim, float(colour_weight), seed, n)).encode())
    h.update(f"numpy {np.__version__} cv2 {cv2.__version__}".encode())
    return cache_root() / "descriptors" / f"vlad_{h.hexdigest()[:16]}.npz"


def _load_model(path: Path, words: int, pca_dim: int):
    """(mean, basis, codebook) from a cache file, or None (absent, unreadable, wrong shapes)."""
    if not path.exists():
        return None
    try:
        with np.load(path) as z:
            mean, basis, codebook = (np.asarray(z[k]) for k in ("mean", "basis", "codebook"))
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as e:
        log.debug("descriptor cache %s unreadable (%s): rebuilding", path, e)
        return None
    shapes = ((GRAD_DIM,), (GRAD_DIM, pca_dim), (words, pca_dim + 3))
    arrays = (mean, basis, codebook)
    if any(a.shape != s or a.dtype != np.float32 for a, s in zip(arrays, shapes, strict=True)):
        return None
    if not all(np.isfinite(a).all() for a in arrays):
        return None
    return mean, basis, codebook


def _store_model(path: Path, mean: np.ndarray, basis: np.ndarray, codebook: np.ndarray) -> None:
    """Write the cache file atomically; a cache that cannot be written is skipped."""
    from mcnd.fileio import write_atomic_with

    try:
        write_atomic_with(path, lambda f: np.savez(f, mean=mean, basis=basis, codebook=codebook))
    except OSError as e:
        log.debug("descriptor cache %s not written (%s)", path, e)


def _nearest(x: np.ndarray, c: np.ndarray) -> np.ndarray:
    return np.argmin((x * x).sum(1)[:, None] - 2 * x @ c.T + (c * c).sum(1)[None], axis=1)


class VladDescriptor:
    """VLAD global descriptor with a codebook built from procedural textures.

    words: codebook size K; pca_dim: gradient dims kept (the local feature
    is pca_dim + 3 colour dims, D); colour_weight: scale of the colour dims
    against the gradient ones; seed, n_textures: the training textures.
    describe() returns K * D uint8 values (512 bytes by default). cache: load the
    trained model from (and store it in) the descriptor cache (module doc).
    """

    def __init__(
        self,
        words: int = 16,
        pca_dim: int = 29,
        colour_weight: float = 1.0,
        seed: int = 0,
        n_textures: int = 64,
        cache: bool = True,
    ):
        if words * (pca_dim + 3) > 1024:
            raise ValueError(f"{words} x {pca_dim + 3} values exceed 1 KB")
        self.words = words
        self.pca_dim = pca_dim
        self.colour_weight = colour_weight
        path = _cache_path(words, pca_dim, colour_weight, seed, n_textures) if cache else None
        loaded = _load_model(path, words, pca_dim) if path is not None else None
        if loaded is not None:
            self.mean, self.basis, self.codebook = loaded
        else:
            self._train(seed, n_textures)
            if path is not None:
                _store_model(path, self.mean, self.basis, self.codebook)
        h = hashlib.sha1()
        for a in (self.mean, self.basis, self.codebook):
            h.update(np.round(a.astype(np.float64), 3).tobytes())
        self.fingerprint = h.hexdigest()[:8]

    def _train(self, seed: int, n_textures: int) -> None:
        """mean (128,), basis (128, pca_dim), codebook (words, D), float32, from the
        procedural textures of `seed`."""
        rng = np.random.default_rng(seed)
        feats = [local_features(img) for img in procedural_textures(n_textures, seed)]
        g = np.concatenate([f[0] for f in feats]).astype(np.float64)
        col = np.concatenate([f[1] for f in feats]).astype(np.float64)
        self.mean = g.mean(0)
        c = g - self.mean
        evals, evecs = np.linalg.eigh(c.T @ c / len(c))
        vt = evecs[:, ::-1].T  # principal directions, largest variance first
        # fix each component's sign so the basis is unique
        vt *= np.where(vt[np.arange(len(vt)), np.abs(vt).argmax(1)] < 0, -1.0, 1.0)[:, None]
        self.basis = vt[: self.pca_dim].T  # (128, pca_dim)
        x = self._project(g, col)
        self.codebook = _kmeans(x, self.words, iters=25, rng=rng)
        # round the model so its fingerprint is stable to the last bits of the SVD/k-means
        self.mean = self.mean.astype(np.float32)
        self.basis = self.basis.astype(np.float32)
        self.codebook = self.codebook.astype(np.float32)

    @property
    def dim(self) -> int:
        """Values (= bytes) of one descriptor."""
        return self.words * (self.pca_dim + 3)

    @property
    def name(self) -> str:
        """Method name for KeyframeDescriptors.method: ``vlad<K>x<D>-<codebook hash>``."""
        return f"vlad{self.words}x{self.pca_dim + 3}-{self.fingerprint}"

    def _project(self, g: np.ndarray, col: np.ndarray) -> np.ndarray:
        return np.concatenate([(g - self.mean) @ self.basis, self.colour_weight * col], axis=1)

    def vlad(self, rgb: np.ndarray) -> np.ndarray:
        """(K * D,) float32 normalised VLAD vector of an (H, W, 3) uint8 image (unit norm or 0)."""
        g, col = local_features(rgb)
        x = self._project(g, col).astype(np.float32)
        assign = _nearest(x, self.codebook)
        v = np.zeros_like(self.codebook)
        np.add.at(v, assign, x - self.codebook[assign])
        v = np.sign(v) * np.sqrt(np.abs(v))
        v /= np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-12)
        v = v.ravel()
        return (v / max(float(np.linalg.norm(v)), 1e-12)).astype(np.float32)

    def describe(self, rgb: np.ndarray) -> np.ndarray:
        """(K * D,) uint8 descriptor (int8 + 128) of an (H, W, 3) uint8 RGB image."""
        v = self.vlad(rgb)
        m = float(np.abs(v).max())
        q = np.rint(v / m * 127) if m > 0 else np.zeros_like(v)
        return (q.astype(np.int16) + 128).astype(np.uint8)


def similarity(a: np.ndarray, b: np.ndarray) -> float:
    """Cosine similarity in [-1, 1] of two uint8 descriptors from :meth:`VladDescriptor.describe`."""
    x = a.astype(np.float32) - 128
    y = b.astype(np.float32) - 128
    den = float(np.linalg.norm(x) * np.linalg.norm(y))
    return float(x @ y) / den if den > 0 else 0.0


def similarity_matrix(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N, D) x (M, D) uint8 descriptors -> (N, M) float32 cosine similarities."""
    x = a.astype(np.float32) - 128
    y = b.astype(np.float32) - 128
    x /= np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-12)
    y /= np.maximum(np.linalg.norm(y, axis=1, keepdims=True), 1e-12)
    return x @ y.T


@functools.cache
def default_model() -> VladDescriptor:
    """The default descriptor model, built once per process."""
    return VladDescriptor()


def describe(rgb: np.ndarray) -> np.ndarray:
    """(512,) uint8 global descriptor of an (H, W, 3) uint8 image, with the default model."""
    return default_model().describe(rgb)
