"""RGB-D frames: colour + depth images + pinhole intrinsics (+ optional camera pose) -> a cloud.

* colour: ``.png`` / ``.jpg`` (read with OpenCV, returned RGB ``uint8``);
* depth: ``.npy`` -- integer (e.g. ``uint16`` millimetres, divided by ``depth_scale``) or float
  (metres, used as is) -- or a 16-bit ``.png`` (divided by ``depth_scale``). Zero, NaN and inf
  depths mean "no measurement" and become 0;
* intrinsics: a ``(3, 3)`` ``K``, four numbers ``(fx, fy, cx, cy)``, a ``.npy`` holding either,
  or a ``.json`` / ``.yaml`` (:func:`load_intrinsics`): keys ``fx fy cx cy``; ``K`` or ``k``
  (9 numbers row-major, or 3x3: a ROS ``CameraInfo`` as JSON or as ``rostopic echo`` prints it);
  ``intrinsic_matrix`` (9 numbers COLUMN-major: open3d's ``PinholeCameraIntrinsic`` JSON); or
  ``camera_matrix.data`` (row-major: the YAML ROS ``camera_calibration`` writes). A
  ``width``/``height`` (or ``image_width``/``image_height``) stated there must match the images;
* pose: ``T_world_from_camera`` as a ``(4, 4)`` array or a ``.npy`` path (OpenCV camera frame).

Images are untrusted: their size is read from the file header (:func:`image_shape`) and checked
against :data:`MAX_IMAGE_PIXELS` -- and colour against depth -- before anything is decoded.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from grim._validate import as_array
from grim.errors import InputError, LoadError
from grim.geometry import backproject_pixels, transform_points
from grim.io._files import PathLike, as_load_error, check_exists, check_numeric, load_npy
from grim.types import FeatureCloud, RGBDView

COLOR_SUFFIXES: tuple[str, ...] = (".png", ".jpg", ".jpeg")
DEPTH_SUFFIXES: tuple[str, ...] = (".npy", ".png")
INTRINSICS_SUFFIXES: tuple[str, ...] = (".npy", ".json", ".yaml", ".yml")
MAX_INTRINSICS_BYTES = 1 << 20
"""An intrinsics ``.json`` / ``.yaml`` larger than this (1 MiB) is refused before it is parsed."""
_MAX_SIDE = 100_000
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


_DOC_KEYS = "fx, fy, cx, cy; K or k; intrinsic_matrix; or camera_matrix"


def _read_doc(p: Path, label: str) -> dict[str, Any]:
    """The mapping in an intrinsics ``.json`` / ``.yaml`` (the first YAML document that holds
    one: ``rostopic echo`` ends each message with ``---``)."""
    check_exists(p, label)
    size = p.stat().st_size
    if size > MAX_INTRINSICS_BYTES:
        raise LoadError(
            f"{label}: {size:,} bytes; an intrinsics file may hold at most {MAX_INTRINSICS_BYTES:,}"
        )
    # Messages never quote the file (keys, values): it may be any file on the server.
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise LoadError(f"{label}: not readable UTF-8 text") from exc
    if p.suffix.lower() == ".json":
        try:
            doc = json.loads(text)
        except json.JSONDecodeError as exc:
            raise LoadError(f"{label}: not valid JSON") from exc
    else:
        try:
            import yaml
        except ImportError as exc:  # pragma: no cover - a declared dependency
            raise LoadError(f"{label}: reading YAML intrinsics needs PyYAML") from exc
        doc = None
        try:  # stop at the first message: a later one may be cut short (Ctrl-C on the echo)
            for candidate in yaml.safe_load_all(text):
                if candidate is not None:
                    doc = candidate
                    break
        except yaml.YAMLError as exc:
            raise LoadError(f"{label}: not valid YAML (plain YAML only, no tags)") from exc
    if not isinstance(doc, dict):
        raise LoadError(f"{label}: expected a mapping with {_DOC_KEYS}")
    return doc


def _is_number(x: object) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool)


def _nine(val: object, label: str, key: str, *, nested: bool) -> np.ndarray:
    """9 plain numbers from a flat list (or, when ``nested``, 3 rows of 3), checked element by
    element before NumPy sees them (a YAML alias bomb is never walked)."""
    flat: list[object] | None = None
    if isinstance(val, list) and len(val) == 9:
        flat = val
    elif nested and isinstance(val, list) and len(val) == 3:
        if all(isinstance(r, list) and len(r) == 3 for r in val):
            flat = [x for r in val for x in r]
    if flat is None:
        shape = "9 numbers or 3 rows of 3" if nested else "a list of 9 numbers"
        raise LoadError(f"{label}: {key!r} must be {shape}")
    if not all(_is_number(x) for x in flat):
        raise LoadError(f"{label}: {key!r} must hold numbers only")
    arr = np.array(flat, dtype=np.float64)
    if not np.all(np.isfinite(arr)):
        raise LoadError(f"{label}: {key!r} holds a non-finite number")
    return arr


def _pinhole(K: np.ndarray, label: str, key: str, order: str) -> np.ndarray:
    """``K`` when it is ``[[fx, s, cx], [0, fy, cy], [0, 0, 1]]`` with ``fx, fy > 0``, else a
    message that names ``key`` and the element order it is read in (the usual mistake)."""
    ok = K[1, 0] == 0 and np.array_equal(K[2], [0.0, 0.0, 1.0]) and K[0, 0] > 0 and K[1, 1] > 0
    if not ok:
        raise LoadError(
            f"{label}: {key!r} read {order} is not a pinhole matrix [[fx, 0, cx], [0, fy, cy], "
            "[0, 0, 1]] with fx, fy > 0"
        )
    return K


def _doc_size(doc: dict[str, Any], label: str) -> tuple[int, int] | None:
    """``(height, width)`` the intrinsics are stated for, or ``None``."""
    for wk, hk in (("width", "height"), ("image_width", "image_height")):
        if wk in doc or hk in doc:
            w, h = doc.get(wk), doc.get(hk)
            good = all(
                isinstance(v, int) and not isinstance(v, bool) and 0 < v <= _MAX_SIDE
                for v in (w, h)
            )
            if not good:
                raise LoadError(
                    f"{label}: {wk!r} and {hk!r} must both be whole numbers of pixels "
                    f"(1 to {_MAX_SIDE:,})"
                )
            assert isinstance(w, int) and isinstance(h, int)
            return h, w
    return None


def _intrinsics_from_doc(
    doc: dict[str, Any], label: str
) -> tuple[np.ndarray, tuple[int, int] | None]:
    size = _doc_size(doc, label)
    if "intrinsic_matrix" in doc:  # open3d PinholeCameraIntrinsic: column-major
        flat = _nine(doc["intrinsic_matrix"], label, "intrinsic_matrix", nested=False)
        K = _pinhole(flat.reshape(3, 3, order="F"), label, "intrinsic_matrix", "column-major")
        return K, size
    for key in ("K", "k"):  # ROS CameraInfo (ROS 1 K, ROS 2 k), or our own JSON: row-major
        if key in doc:
            flat = _nine(doc[key], label, key, nested=True)
            return _pinhole(flat.reshape(3, 3), label, key, "row-major"), size
    if "camera_matrix" in doc:  # ROS camera_calibration's YAML: {rows, cols, data}
        cm = doc["camera_matrix"]
        if not isinstance(cm, dict) or "data" not in cm:
            raise LoadError(f"{label}: 'camera_matrix' must be a mapping with 'data'")
        flat = _nine(cm["data"], label, "camera_matrix.data", nested=False)
        return _pinhole(flat.reshape(3, 3), label, "camera_matrix.data", "row-major"), size
    keys = ("fx", "fy", "cx", "cy")
    missing = [k for k in keys if k not in doc]
    if len(missing) == len(keys):
        raise LoadError(f"{label}: no intrinsics (expected {_DOC_KEYS})")
    if missing:
        raise LoadError(f"{label}: missing key(s) {', '.join(missing)} (expected {_DOC_KEYS})")
    if not all(_is_number(doc[k]) for k in keys):
        raise LoadError(f"{label}: intrinsics must be numbers")
    return _intrinsics_from_array(np.array([doc[k] for k in keys], np.float64), label), size


def _read_intrinsics(
    intrinsics: np.ndarray | PathLike,
) -> tuple[np.ndarray, tuple[int, int] | None]:
    """``(K, (height, width) or None)``: the size is known only from a JSON/YAML stating it."""
    if isinstance(intrinsics, str | Path):
        p = Path(intrinsics)
        label = str(p)
        suffix = p.suffix.lower()
        if suffix == ".npy":
            return _intrinsics_from_array(load_npy(p, label), label), None
        if suffix in INTRINSICS_SUFFIXES:
            return _intrinsics_from_doc(_read_doc(p, label), label)
        raise LoadError(f"{label}: intrinsics file must be one of {', '.join(INTRINSICS_SUFFIXES)}")
    arr = np.asarray(intrinsics)
    if arr.dtype == object:
        raise InputError("intrinsics: expected numbers, got an object array")
    return _intrinsics_from_array(arr, "intrinsics"), None


def load_intrinsics(intrinsics: np.ndarray | PathLike) -> np.ndarray:
    """A ``(3, 3)`` ``K`` from an array, a ``.npy`` or a ``.json`` / ``.yaml`` file.

    The files (module docstring): ``fx fy cx cy``; ROS ``CameraInfo`` ``K`` / ``k`` (row-major,
    JSON or the YAML of ``rostopic echo``); open3d's ``intrinsic_matrix`` (column-major); ROS
    ``camera_calibration``'s ``camera_matrix.data``. Messages name the expected field, never
    the file's own keys or values.

    Raises:
        LoadError: a missing, unreadable or too large file, no recognised field, a field that is
            not 9 numbers, or a matrix that is not ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]``.
        InputError: an object array.
    """
    return _read_intrinsics(intrinsics)[0]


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
        intrinsics: ``(3, 3)`` K, ``(fx, fy, cx, cy)``, or a ``.npy`` / ``.json`` / ``.yaml``
            path (:func:`load_intrinsics`).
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
    K, size = _read_intrinsics(intrinsics)
    label = str(intrinsics) if isinstance(intrinsics, str | Path) else "intrinsics"
    if size is not None and size != color.shape[:2]:
        h, w = color.shape[:2]
        raise LoadError(
            f"{label}: states another image size than {cp.name} ({w}x{h}); intrinsics hold "
            "for the resolution they were calibrated at"
        )
    T = _load_pose(pose)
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
