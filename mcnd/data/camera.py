"""Camera files and known intrinsics.

Two JSON forms are read: the flat one mcnd writes
(`{width, height, fx, fy, cx, cy, depth_scale}`) and Replica / NICE-SLAM's
`cam_params.json` (`{"camera": {w, h, fx, fy, cx, cy, scale}}`). The depth
scale is optional in both; the layout's default applies when it is absent.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass
from pathlib import Path

from mcnd.errors import InputError
from mcnd.types import Intrinsics

CAMERA_FILE_NAMES = ("cam.json", "cam_params.json")

# TUM RGB-D published colour intrinsics (all 640x480), by the folder name's freiburgN.
TUM_INTRINSICS = {
    "freiburg1": Intrinsics(640, 480, 517.3, 516.5, 318.6, 255.3),
    "freiburg2": Intrinsics(640, 480, 520.9, 521.0, 325.1, 249.7),
    "freiburg3": Intrinsics(640, 480, 535.4, 539.2, 320.1, 247.6),
}
# The ROS default, which TUM recommends for sequences of unknown camera.
TUM_DEFAULT_INTRINSICS = Intrinsics(640, 480, 525.0, 525.0, 319.5, 239.5)

# Accepted spellings of each field (flat form first).
_FIELDS = {
    "width": ("width", "w"),
    "height": ("height", "h"),
    "fx": ("fx",),
    "fy": ("fy",),
    "cx": ("cx",),
    "cy": ("cy",),
}
_SCALE_NAMES = ("depth_scale", "scale", "png_depth_scale")


@dataclass(frozen=True)
class CameraSpec:
    """What a camera file says: intrinsics, and the depth scale when it gives one."""

    intrinsics: Intrinsics
    depth_scale: float | None
    path: Path


def read_camera_file(path: str | Path) -> CameraSpec:
    """Parse a cam.json / cam_params.json; InputError naming the file on any problem."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "camera file not found")
    try:
        raw = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise InputError(path, f"not a readable JSON camera file ({e})") from None
    if isinstance(raw, dict) and isinstance(raw.get("camera"), dict):
        raw = raw["camera"]
    if not isinstance(raw, dict):
        raise InputError(path, "expected a JSON object with width, height, fx, fy, cx, cy")

    values: dict[str, float] = {}
    missing = []
    for name, aliases in _FIELDS.items():
        key = next((a for a in aliases if a in raw), None)
        if key is None:
            missing.append(name)
            continue
        values[name] = _number(path, key, raw[key])
    if missing:
        raise InputError(path, f"camera file is missing field(s): {', '.join(missing)}")
    scale_key = next((a for a in _SCALE_NAMES if a in raw), None)
    depth_scale = _number(path, scale_key, raw[scale_key]) if scale_key else None

    for name in ("width", "height", "fx", "fy"):
        if values[name] <= 0:
            raise InputError(path, f"field {name} must be positive, got {values[name]:g}")
    if depth_scale is not None and depth_scale <= 0:
        raise InputError(path, f"field {scale_key} must be positive, got {depth_scale:g}")
    for name in ("width", "height"):
        if values[name] != int(values[name]):
            raise InputError(path, f"field {name} must be an integer, got {values[name]:g}")
    intr = Intrinsics(
        width=int(values["width"]),
        height=int(values["height"]),
        fx=values["fx"],
        fy=values["fy"],
        cx=values["cx"],
        cy=values["cy"],
    )
    return CameraSpec(intrinsics=intr, depth_scale=depth_scale, path=path)


def _number(path: Path, key: str, value: object) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise InputError(path, f"field {key} must be a finite number, got {value!r}")
    return float(value)


def find_camera_file(folder: str | Path, parents: int = 1) -> Path | None:
    """cam.json or cam_params.json in `folder`, else in up to `parents` folders above it."""
    here = Path(folder).resolve()
    for _ in range(parents + 1):
        for name in CAMERA_FILE_NAMES:
            if (here / name).is_file():
                return here / name
        here = here.parent
    return None


def tum_intrinsics_for(folder: str | Path) -> Intrinsics:
    """TUM intrinsics by the folder name (freiburg1/2/3), else the ROS default."""
    name = Path(folder).resolve().name.lower()
    for key, intr in TUM_INTRINSICS.items():
        if key in name:
            return intr
    return TUM_DEFAULT_INTRINSICS


def parse_size(spec: str, what: str = "--resize") -> tuple[int, int]:
    """'320x240' -> (320, 240); InputError on anything else."""
    m = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", str(spec))
    if not m or int(m.group(1)) <= 0 or int(m.group(2)) <= 0:
        raise InputError(
            what, f"expected WIDTHxHEIGHT with positive integers (e.g. 320x240), got {spec!r}"
        )
    return int(m.group(1)), int(m.group(2))
