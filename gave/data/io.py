"""Reading one RGB-D frame from disk, with errors that name the file.

Every reader in gave.data lists its frames as `Frame` records; pixels are read only
when a pair is loaded."""

import os
from dataclasses import dataclass

import numpy as np
from PIL import Image, UnidentifiedImageError

from ..errors import UserError

# Plausible pinhole intrinsics, in pixels: a larger focal length or principal point is a
# unit or typing mistake (and overflows the projections downstream).
MAX_INTRINSIC = 1e6


class DataError(UserError, ValueError):
    """A dataset file is missing, unreadable or inconsistent; the message names it."""


@dataclass(frozen=True)
class Frame:
    """One RGB-D frame: its files, its camera-to-world pose and colour intrinsics.

    `number` is the frame's position in the original recording (it orders frames and
    sets the pair spacing); depth_scale converts the stored depth to metres."""

    color: str
    depth: str
    pose: np.ndarray  # (4, 4) camera-to-world, metres
    K: np.ndarray  # (3, 3)
    number: int
    depth_scale: float = 1000.0
    # ScanNet stores colour at a higher resolution than depth: resize it to the depth's.
    resize_color_to_depth: bool = False


def require_file(path):
    if not os.path.isfile(path):
        raise DataError(f"missing file: {path}")
    return path


# How each PIL mode of a colour image becomes 8-bit RGB. PIL's convert("RGB") is exact for
# these (palette looked up, alpha and padding dropped, grey repeated):
EIGHT_BIT_MODES = ("1", "L", "LA", "P", "PA", "RGB", "RGBA", "RGBX", "CMYK", "YCbCr")
# 16-bit grey (a 16-bit PNG; PIL's "I" is how older Pillows open one): convert("RGB") would
# clip every value above 255 to white, so these are scaled from 0..65535 to 0..255 instead.
SIXTEEN_BIT_MODES = ("I;16", "I;16L", "I;16B", "I;16N", "I")
# Any other mode ("F": floats of no fixed range, "I;32", "LAB", "HSV") is refused by name.


def _sixteen_bit(im, path, what):
    """The values of a 16-bit grey image as uint16 (refused where mode I holds values
    outside 0..65535, which no 16-bit file does)."""
    raw = np.asarray(im)
    if raw.size and (raw.min() < 0 or raw.max() > 65535):
        raise DataError(f"{what} {path}: PIL mode {im.mode} with values {raw.min()}..{raw.max()}, outside the "
                        f"0..65535 of a 16-bit image")
    return raw.astype(np.uint16)


def read_color(path):
    """(H, W, 3) uint8 RGB, from any mode of EIGHT_BIT_MODES or SIXTEEN_BIT_MODES."""
    require_file(path)
    try:
        with Image.open(path) as im:
            if im.mode in EIGHT_BIT_MODES:
                return np.asarray(im.convert("RGB"))
            if im.mode not in SIXTEEN_BIT_MODES:
                raise DataError(f"colour image {path}: PIL mode {im.mode!r} is not one this reads (8-bit "
                                f"{', '.join(EIGHT_BIT_MODES)}, or 16-bit grey); save it as 8-bit RGB")
            grey = _sixteen_bit(im, path, "colour image")
    except (UnidentifiedImageError, OSError) as e:
        raise DataError(f"unreadable colour image {path}: {e}") from e
    grey = ((grey.astype(np.uint32) * 255 + 32767) // 65535).astype(np.uint8)  # rounded to the nearest
    return np.repeat(grey[..., None], 3, axis=2)


def read_depth(path, scale):
    """(H, W) float32 metres, 0 where the sensor gave no measurement; from a 16-bit grey
    image (SIXTEEN_BIT_MODES, either byte order)."""
    require_file(path)
    try:
        with Image.open(path) as im:
            if im.mode not in SIXTEEN_BIT_MODES:
                raise DataError(f"depth image {path}: expected a single-channel 16-bit PNG, got PIL mode "
                                f"{im.mode!r} (size {im.size[0]}x{im.size[1]})")
            raw = _sixteen_bit(im, path, "depth image")
    except (UnidentifiedImageError, OSError) as e:
        raise DataError(f"unreadable depth image {path}: {e}") from e
    return raw.astype(np.float32) / np.float32(scale)


def _first_non_finite_line(path):
    with open(path, encoding="utf-8", errors="replace") as f:
        for k, line in enumerate(f, 1):
            try:
                if not all(np.isfinite(float(v)) for v in line.split()):
                    return k, line.strip()
            except ValueError:
                return k, line.strip()
    return None, None


def read_matrix(path, shape):
    require_file(path)
    try:
        m = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except ValueError as e:
        k, line = _first_non_finite_line(path)
        where = f", line {k} ({line!r})" if k else ""
        raise DataError(f"unreadable matrix in {path}{where}: {e}") from e
    if m.shape != shape:
        raise DataError(f"{path}: expected a {shape[0]}x{shape[1]} matrix, got shape {m.shape}")
    return m


def check_rigid(pose, source, tol=1e-3):
    """A camera-to-world pose must be [R t; 0 0 0 1] with R a rotation."""
    pose = np.asarray(pose, dtype=np.float64)
    if pose.shape != (4, 4):
        raise DataError(f"{source}: a pose must be 4x4, got shape {pose.shape}")
    R = pose[:3, :3]
    if (not np.allclose(pose[3], [0, 0, 0, 1], atol=tol)
            or not np.allclose(R @ R.T, np.eye(3), atol=tol) or np.linalg.det(R) < 0):
        raise DataError(f"{source}: not a rigid transform (R must be a rotation, last row 0 0 0 1)")
    return pose


def read_pose(path):
    """4x4 camera-to-world; None when it holds inf or nan (ScanNet's lost-tracking frames)."""
    pose = read_matrix(path, (4, 4))
    if not np.isfinite(pose).all():
        return None
    return check_rigid(pose, path)


def read_intrinsics(path):
    """A 3x3 K, or the 3x3 block of a 4x4 (ScanNet's intrinsic_color.txt)."""
    require_file(path)
    try:
        m = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except ValueError as e:
        k, line = _first_non_finite_line(path)
        where = f", line {k} ({line!r})" if k else ""
        raise DataError(f"unreadable intrinsics in {path}{where}: {e}") from e
    if not np.isfinite(m).all():
        k, line = _first_non_finite_line(path)
        raise DataError(f"{path}, line {k}: intrinsics must be finite numbers, got {line!r}")
    if m.shape == (4, 4):
        m = m[:3, :3]
    if m.shape != (3, 3):
        raise DataError(f"{path}: expected intrinsics as a 3x3 (or 4x4) matrix, got shape {m.shape}")
    problem = pinhole_problem(m)
    if problem:
        raise DataError(f"{path}: {problem}")
    return m


def pinhole_problem(K):
    """None when K is [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy positive and every
    value within MAX_INTRINSIC pixels, else what is wrong."""
    K = np.asarray(K, dtype=np.float64)
    if not np.array_equal(K[2], [0.0, 0.0, 1.0]) or K[1, 0] != 0:
        return f"expected a pinhole matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]], got rows {K.tolist()}"
    if not (K[0, 0] > 0 and K[1, 1] > 0):
        return f"expected positive fx and fy, got {K[0, 0]:g} and {K[1, 1]:g}"
    if np.abs(K).max() > MAX_INTRINSIC:
        return f"expected fx, fy, cx, cy and the skew within {MAX_INTRINSIC:g} pixels, got {K[:2].tolist()}"
    return None
