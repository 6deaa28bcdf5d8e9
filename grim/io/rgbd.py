"""RGB-D frames: colour + depth images + pinhole intrinsics (+ optional camera pose) -> a cloud.

* colour: ``.png`` / ``.jpg`` (read with OpenCV, returned RGB ``uint8``);
* depth: ``.npy`` -- integer (e.g. ``uint16`` millimetres, divided by ``depth_scale``) or float
  (metres, used as is) -- or a 16-bit ``.png`` (divided by ``depth_scale``). Zero, NaN and inf
  depths mean "no measurement" and become 0;
* intrinsics: a ``(3, 3)`` ``K``, four numbers ``(fx, fy, cx, cy)``, a ``.npy`` holding either,
  or a ``.json`` with keys ``fx fy cx cy`` (or ``K``);
* pose: ``T_world_from_camera`` as a ``(4, 4)`` array or a ``.npy`` path (OpenCV camera frame).

Images are untrusted: their size is read from the file header (:func:`image_shape`) and checked
against :data:`MAX_IMAGE_PIXELS` -- and colour against depth -- before anything is decoded.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from grim._validate import as_array
from grim.errors import InputError, LoadError
from grim.geometry import backproject_pixels, transform_points
from grim.io._files import PathLike, as_load_error, check_exists, check_numeric, load_npy
from grim.types import FeatureCloud, RGBDView

COLOR_SUFFIXES: tuple[str, ...] = (".png", ".jpg", ".jpeg")
DEPTH_SUFFIXES: tuple[str, ...] = (".npy", ".png")
MAX_IMAGE_PIXELS = 40_000_000
"""Largest colour / depth / mask image accepted (pixels; 8K video is 33 M), refused from its
header before it is decoded."""


def _npy_shape(path: Path, label: str) -> tuple[int, ...]:
    """The array shape in a ``.npy`` header (nothing else is read)."""
    fmt = np.lib.format
    try:
        with path.open("rb") as f:
            version = fmt.read_magic(f)
            if version == (1, 0):
                shape, _, dtype = fmt.read_array_header_1_0(f)
            elif version == (2, 0):
                shape, _, dtype = fmt.read_array_header_2_0(f)
            else:
                raise LoadError(f"{label}: .npy format version {version} is not read here")
    except (OSError, ValueError, EOFError) as exc:
        raise LoadError(f"{label}: not a readable NumPy file ({exc})") from exc
    if dtype.hasobject:
        raise LoadError(f"{label}: holds a pickled (object) array; pickles are never loaded")
    return tuple(int(n) for n in shape)


def _picture_shape(path: Path, label: str) -> tuple[int, ...]:
    """``(H, W)`` from a PNG / JPEG header (Pillow opens lazily: nothing is decoded)."""
    import warnings

    from PIL import Image

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            with Image.open(path) as img:
                w, h = img.size
    except (OSError, ValueError, Image.DecompressionBombError) as exc:
        raise LoadError(f"{label}: not a readable image ({exc})") from exc
    return int(h), int(w)


def image_shape(path: PathLike) -> tuple[int, ...]:
    """The shape of an image file read from its header alone (``.npy``: the array's shape;
    ``.png`` / ``.jpg``: ``(H, W)``).

    Raises:
        LoadError: the file is missing or unreadable, or larger than :data:`MAX_IMAGE_PIXELS`.
    """
    p = Path(path)
    label = str(p)
    check_exists(p, label)
    shape = _npy_shape(p, label) if p.suffix.lower() == ".npy" else _picture_shape(p, label)
    pixels = int(np.prod(shape[:2], dtype=np.int64)) if len(shape) >= 2 else 0
    if pixels > MAX_IMAGE_PIXELS:
        raise LoadError(
            f"{label}: {shape[1]}x{shape[0]} pixels is over the {MAX_IMAGE_PIXELS:,} pixel limit"
        )
    return shape


def _read_color(path: Path) -> np.ndarray:
    label = str(path)
    if path.suffix.lower() not in COLOR_SUFFIXES:
        raise LoadError(
            f"{label}: colour image must be one of {', '.join(COLOR_SUFFIXES)}, got "
            f"{path.suffix or 'no suffix'!r}"
        )
    check_exists(path, label)
    import cv2

    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None or bgr.size == 0:
        raise LoadError(f"{label}: not a readable image (truncated or not a PNG/JPEG)")
    return np.ascontiguousarray(bgr[:, :, ::-1])


def _read_depth(path: Path, depth_scale: float) -> np.ndarray:
    label = str(path)
    suffix = path.suffix.lower()
    if suffix not in DEPTH_SUFFIXES:
        raise LoadError(
            f"{label}: depth must be one of {', '.join(DEPTH_SUFFIXES)}, got "
            f"{path.suffix or 'no suffix'!r}"
        )
    if suffix == ".npy":
        raw = load_npy(path, label)
    else:
        check_exists(path, label)
        import cv2

        img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if img is None or img.size == 0:
            raise LoadError(f"{label}: not a readable PNG (truncated or corrupt)")
        if img.dtype != np.uint16 or img.ndim != 2:
            raise LoadError(
                f"{label}: a depth PNG must be single-channel 16-bit, got {img.dtype} with "
                f"shape {tuple(img.shape)}"
            )
        raw = img
    if raw.dtype == object or raw.dtype.kind not in "iuf":
        raise LoadError(f"{label}: depth has dtype {raw.dtype} (expected integer or float)")
    if raw.ndim != 2 or raw.size == 0:
        raise LoadError(f"{label}: depth must be an (H, W) image, got shape {tuple(raw.shape)}")
    if raw.dtype.kind == "f":
        depth = np.where(np.isfinite(raw), raw, 0.0).astype(np.float32)
    else:
        depth = (raw.astype(np.float64) / depth_scale).astype(np.float32)
    if np.any(depth < 0):
        raise LoadError(f"{label}: {int(np.count_nonzero(depth < 0))} negative depth values")
    if not np.any(depth > 0):
        raise LoadError(f"{label}: no valid depth (every pixel is 0 or NaN)")
    return depth


def _intrinsics_from_array(arr: np.ndarray, label: str) -> np.ndarray:
    check_numeric(arr, label, "intrinsics")
    a = arr.astype(np.float64)
    if a.shape == (3, 3):
        return a
    if a.shape == (4,):
        fx, fy, cx, cy = a
        return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    raise LoadError(
        f"{label}: intrinsics must be a (3, 3) K or (fx, fy, cx, cy), got shape {tuple(a.shape)}"
    )


def load_intrinsics(intrinsics: np.ndarray | PathLike) -> np.ndarray:
    """A ``(3, 3)`` ``K`` from an array, a ``.npy`` or a ``.json`` (keys ``fx fy cx cy`` or
    ``K``)."""
    if isinstance(intrinsics, str | Path):
        p = Path(intrinsics)
        label = str(p)
        if p.suffix.lower() == ".npy":
            return _intrinsics_from_array(load_npy(p, label), label)
        if p.suffix.lower() == ".json":
            check_exists(p, label)
            # Messages never quote the file (keys, values): it may be any file on the server.
            try:
                doc = json.loads(p.read_text(encoding="utf-8"))
            except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
                raise LoadError(f"{label}: not valid JSON") from exc
            if not isinstance(doc, dict):
                raise LoadError(f"{label}: expected a JSON object with fx, fy, cx, cy (or K)")
            try:
                if "K" in doc:
                    vals = np.asarray(doc["K"], dtype=np.float64)
                else:
                    missing = [k for k in ("fx", "fy", "cx", "cy") if k not in doc]
                    if missing:
                        raise LoadError(
                            f"{label}: missing key(s) {', '.join(missing)} "
                            "(expected fx, fy, cx, cy or K)"
                        )
                    vals = np.asarray([doc[k] for k in ("fx", "fy", "cx", "cy")], np.float64)
            except (TypeError, ValueError) as exc:
                raise LoadError(f"{label}: intrinsics must be numbers") from exc
            return _intrinsics_from_array(vals, label)
        raise LoadError(f"{label}: intrinsics file must be .npy or .json")
    arr = np.asarray(intrinsics)
    if arr.dtype == object:
        raise InputError("intrinsics: expected numbers, got an object array")
    return _intrinsics_from_array(arr, "intrinsics")


def _load_pose(pose: np.ndarray | PathLike | None) -> np.ndarray | None:
    if pose is None:
        return None
    if isinstance(pose, str | Path):
        p = Path(pose)
        arr = load_npy(p, str(p))
        check_numeric(arr, str(p), "pose")
        if arr.shape != (4, 4):
            raise LoadError(f"{p}: pose must be a (4, 4) T_world_from_camera, got {arr.shape}")
        return arr.astype(np.float64)
    return as_array(pose, "pose", shape=(4, 4))


def _size_mismatch(cp: Path, c: tuple[int, ...], dp: Path, d: tuple[int, ...]) -> str:
    return (
        f"{dp}: depth is {d[1]}x{d[0]} but colour {cp} is {c[1]}x{c[0]} (W x H); they must be "
        "registered and equal"
    )


def _check_same_size(cp: Path, dp: Path) -> None:
    """Refuse a colour / depth pair of other sizes (or too large) from the headers alone."""
    for path, allowed, what in (
        (cp, COLOR_SUFFIXES, "colour image"),
        (dp, DEPTH_SUFFIXES, "depth"),
    ):
        if path.suffix.lower() not in allowed:
            raise LoadError(
                f"{path}: {what} must be one of {', '.join(allowed)}, got "
                f"{path.suffix or 'no suffix'!r}"
            )
    c, d = image_shape(cp), image_shape(dp)
    if len(d) != 2:
        raise LoadError(f"{dp}: depth must be an (H, W) image, got shape {d}")
    if d != c[:2]:
        raise LoadError(_size_mismatch(cp, c, dp, d))


def load_rgbd(
    color_path: PathLike,
    depth_path: PathLike,
    intrinsics: np.ndarray | PathLike,
    *,
    depth_scale: float = 1000.0,
    pose: np.ndarray | PathLike | None = None,
    name: str = "",
) -> RGBDView:
    """Read one RGB-D frame into an :class:`RGBDView`.

    Args:
        color_path: ``.png``/``.jpg`` colour image.
        depth_path: ``.npy`` (integer units / ``depth_scale``, or float metres) or 16-bit
            ``.png`` (units / ``depth_scale``), same size as the colour image.
        intrinsics: ``(3, 3)`` K, ``(fx, fy, cx, cy)``, or a ``.npy`` / ``.json`` path.
        depth_scale: depth units per metre for integer depth (1000 = millimetres).
        pose: ``T_world_from_camera`` (4x4 array or ``.npy`` path), or ``None``.
        name: a label for the view (default: the colour file's stem).

    Raises:
        LoadError: a file is missing, unreadable, or of the wrong kind/shape (message names it).
        InputError: bad ``depth_scale``, intrinsics or pose values.
    """
    scale = float(depth_scale)
    if not np.isfinite(scale) or scale <= 0:
        raise InputError(f"depth_scale: must be a positive number, got {depth_scale!r}")
    cp, dp = Path(color_path), Path(depth_path)
    _check_same_size(cp, dp)
    color = _read_color(cp)
    depth = _read_depth(dp, scale)
    if depth.shape != color.shape[:2]:
        raise LoadError(_size_mismatch(cp, color.shape[:2], dp, depth.shape))
    K = load_intrinsics(intrinsics)
    T = _load_pose(pose)
    label = str(intrinsics) if isinstance(intrinsics, str | Path) else "intrinsics"
    with as_load_error(f"{cp.name}/{dp.name} ({label})"):
        return RGBDView(color=color, depth=depth, K=K, T_world_from_camera=T, name=name or cp.stem)


def rgbd_to_cloud(
    view: RGBDView,
    *,
    mask: np.ndarray | None = None,
    depth_min: float = 0.05,
    depth_max: float = 5.0,
    stride: int = 1,
) -> tuple[FeatureCloud, np.ndarray]:
    """Back-project a view's valid depth pixels into a coloured cloud.

    Args:
        view: the frame.
        mask: ``(H, W)`` bool, True where pixels may be used (e.g. an object mask), or ``None``.
        depth_min, depth_max: keep pixels with ``depth_min <= depth <= depth_max`` (metres).
        stride: use every ``stride``-th row and column.

    Returns:
        ``(cloud, pixels)``: the cloud in the world frame when ``view.T_world_from_camera`` is
        set, else in the camera frame, coloured from the image; and ``(N, 2)`` int64
        ``(row, col)`` of each point's pixel.

    Raises:
        InputError: bad arguments, or no pixel passes the mask and depth range.
    """
    if not isinstance(view, RGBDView):
        raise InputError(f"view: expected an RGBDView, got {type(view).__name__}")
    if not isinstance(stride, int | np.integer) or isinstance(stride, bool) or stride < 1:
        raise InputError(f"stride: must be an integer >= 1, got {stride!r}")
    lo, hi = float(depth_min), float(depth_max)
    if not (np.isfinite(lo) and np.isfinite(hi) and 0 <= lo < hi):
        raise InputError(f"depth range: need 0 <= depth_min < depth_max, got {lo}, {hi}")
    h, w = view.shape
    keep = (view.depth >= lo) & (view.depth <= hi) & (view.depth > 0)
    if mask is not None:
        m = np.asarray(mask)
        if m.shape != (h, w) or m.dtype != bool:
            raise InputError(f"mask: expected ({h}, {w}) bool, got {m.shape} {m.dtype}")
        keep &= m
    if stride > 1:
        grid = np.zeros((h, w), dtype=bool)
        grid[::stride, ::stride] = True
        keep &= grid
    rows, cols = np.nonzero(keep)
    if len(rows) == 0:
        raise InputError(
            f"view {view.name!r}: no pixel has depth in [{lo}, {hi}] m"
            + (" inside the mask" if mask is not None else "")
        )
    z = view.depth[rows, cols].astype(np.float64)
    pts = backproject_pixels(rows, cols, z, view.K)
    if view.T_world_from_camera is not None:
        pts = transform_points(view.T_world_from_camera, pts)
    cloud = FeatureCloud(points=pts, colors=view.color[rows, cols])
    return cloud, np.stack([rows, cols], axis=1).astype(np.int64)
