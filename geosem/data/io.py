"""Image decoding for the loaders: OpenCV, reduced-size JPEG decoding, INTER_AREA resizing.

Every function works on whole arrays (no Python loops over pixels). Images come back as
``uint8 [H, W, 3]`` RGB arrays; :func:`to_chw_float` turns them into ``float32 [3, H, W]`` in
``[0, 1]``. Bad files raise :class:`DataError` naming the file and what was expected.
"""

from __future__ import annotations

import functools
import logging
import math
import os
import struct
import sys
import threading
from pathlib import Path, PurePosixPath

import cv2
import numpy as np

_JPEG_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}
_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
_PNG_END = b"IEND\xaeB`\x82"
log = logging.getLogger(__name__)
_REDUCED = ((8, cv2.IMREAD_REDUCED_COLOR_8), (4, cv2.IMREAD_REDUCED_COLOR_4), (2, cv2.IMREAD_REDUCED_COLOR_2))
# OpenCV >= 4.11 decodes straight to RGB (libjpeg-turbo / libpng write RGB); older ones need cvtColor
_COLOR_RGB = getattr(cv2, "IMREAD_COLOR_RGB", None)
# separable area resize (area_resize): the longest period handled by the matrix path, and the
# largest single BLAS product it issues (OpenBLAS stays single-threaded below 2^18 multiply-adds;
# a wider vertical pass goes to cv2.resize, the horizontal one is split over columns)
AREA_MAX_PERIOD = 32
_AREA_MAX_GEMM = 1 << 18
_AREA_STRIP_ROWS = 64  # input rows per strip of area_resize (~2 MB of float32 at 1024 x 3 columns)


class DataError(ValueError):
    """A dataset file, folder or label line that does not match what the loader expects."""


def check_name(name: str, path, lineno: int, what: str, parts: int = 1) -> str:
    """A path of ``parts`` components from a label line, refused unless it stays inside its root:
    no absolute path, no empty, ``.`` or ``..`` component, no backslash."""
    comps = PurePosixPath(name).parts
    bad = (name.startswith("/") or "\\" in name or len(comps) != parts or name.count("/") != parts - 1
           or any(c in ("", ".", "..") for c in name.split("/")))
    if bad:
        shape = "a plain file name" if parts == 1 else f"a relative path of {parts} components"
        raise DataError(f"{path}:{lineno}: {what} '{name}' must be {shape} inside the dataset root "
                        f"(no '..', no absolute path)")
    return name


def inside_root(root: Path, rel: str) -> Path:
    """``root / rel``; a DataError when ``rel`` would leave ``root`` (lexically: symlinks inside
    the root may point anywhere, as a dataset's own layout decides)."""
    norm = os.path.normpath(rel)
    if os.path.isabs(rel) or norm == ".." or norm.startswith("../"):
        raise DataError(f"{root}: sample path '{rel}' leaves the dataset root")
    return root / rel


# libjpeg reports damaged entropy-coded data as a warning on fd 2 and still returns an image
_JPEG_WARNINGS = ("Corrupt JPEG data", "Premature end of JPEG file", "Invalid SOS parameters",
                  "Bogus marker length", "Unsupported marker type")
_CAPTURE = threading.Lock()
_capture_file: dict[int, object] = {}  # pid -> temporary file receiving fd 2 during a decode


def _stderr_sink():
    import tempfile

    f = _capture_file.get(os.getpid())
    if f is None:
        f = _capture_file[os.getpid()] = tempfile.TemporaryFile()
    return f


def imdecode_checked(buf: np.ndarray, flag: int, fmt: str, path) -> np.ndarray:
    """``cv2.imdecode`` that turns libjpeg's corrupt-data warnings into a :class:`DataError`.

    libjpeg writes them to file descriptor 2 and returns a partly grey image; fd 2 is pointed at
    a per-process temporary file for the decode (one decode at a time per process) and anything
    else written there meanwhile is passed on to the real stderr.
    """
    if fmt != "jpeg":
        img = cv2.imdecode(buf, flag)
    else:
        with _CAPTURE:
            sink = _stderr_sink()
            sys.stderr.flush()
            saved = os.dup(2)
            try:
                os.dup2(sink.fileno(), 2)
                img = cv2.imdecode(buf, flag)
            finally:
                os.dup2(saved, 2)
                os.close(saved)
            sink.seek(0)
            text = sink.read().decode(errors="replace")
            sink.seek(0)
            sink.truncate()
        if text:
            warned = [ln for ln in text.splitlines() if any(w in ln for w in _JPEG_WARNINGS)]
            other = [ln for ln in text.splitlines() if ln not in warned]
            if other:
                sys.stderr.write("\n".join(other) + "\n")
            if warned:
                raise DataError(f"{path}: corrupt JPEG data (libjpeg: {warned[0].strip()}); "
                                f"re-download or re-extract it")
    if img is None:
        raise DataError(f"{path}: corrupt {fmt.upper()} file (OpenCV could not decode it)")
    return img


def read_text(path: Path, what: str) -> str:
    """A UTF-8 text file; a DataError naming the file (and the first bad byte) when it is not."""
    try:
        return Path(path).read_text(encoding="utf-8")
    except FileNotFoundError:
        raise DataError(f"{path}: {what} not found") from None
    except UnicodeDecodeError as e:
        line = e.object[: e.start].count(b"\n") + 1
        raise DataError(f"{path}:{line}: {what} is not UTF-8 text (byte 0x{e.object[e.start]:02x} at offset "
                        f"{e.start}); expected a plain text file") from None
    except OSError as e:
        raise DataError(f"{path}: cannot read the {what} ({e.strerror or e})") from None


def parse_lines(path: Path, parse, what: str, bad_lines: list[str] | None = None) -> list:
    """``parse(line, path, lineno)`` for every non-blank line of a text file ``what``.

    With ``bad_lines`` given, a line whose parse raises :class:`DataError` is recorded there and
    skipped instead of raising (check-data collects them all).
    """
    if not path.is_file():
        raise DataError(f"{path}: {what} not found")
    out, skipped = [], []
    for lineno, line in enumerate(read_text(path, what).split("\n"), 1):
        if not line.strip():
            continue
        try:
            out.append(parse(line, path, lineno))
        except DataError as e:
            if bad_lines is None:
                raise
            skipped.append(str(e))
    if skipped:
        bad_lines.extend(skipped)
        log.warning("%s: skipped %d malformed line(s) of %d (data.skip_bad_samples=true); first: %s",
                    path, len(skipped), len(out) + len(skipped), skipped[0])
    return out


def read_bytes(path: str | Path) -> np.ndarray:
    """The whole file as ``uint8 [N]``; a missing file is a :class:`DataError`."""
    try:
        return np.fromfile(str(path), dtype=np.uint8)
    except FileNotFoundError:
        raise DataError(f"{path}: image file not found") from None
    except OSError as e:
        raise DataError(f"{path}: cannot read image file ({e})") from None


def _jpeg_size(buf: bytes) -> tuple[int, int] | None:
    i = 2
    while i + 9 < len(buf):
        if buf[i] != 0xFF:
            return None
        marker = buf[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker in _JPEG_SOF:
            h, w = struct.unpack(">HH", buf[i + 5 : i + 9])
            return h, w
        (seg_len,) = struct.unpack(">H", buf[i + 2 : i + 4])
        i += 2 + seg_len
    return None


def header_size(buf: np.ndarray | bytes, path: str | Path = "<buffer>") -> tuple[str, int, int]:
    """``(format, height, width)`` read from a PNG / JPEG header without decoding pixels."""
    head = bytes(buf[:65536])
    if head[:8] == _PNG_MAGIC and head[12:16] == b"IHDR":
        w, h = struct.unpack(">II", head[16:24])
        return "png", h, w
    if head[:2] == b"\xff\xd8":
        size = _jpeg_size(head) or _jpeg_size(bytes(buf))
        if size is not None:
            return "jpeg", size[0], size[1]
        raise DataError(f"{path}: JPEG header without a frame (SOF) marker: corrupt file")
    raise DataError(f"{path}: not a PNG or JPEG file (expected an image; got {len(buf)} bytes)")


def image_size(path: str | Path) -> tuple[int, int]:
    """``(height, width)`` of an image file from its header (reads at most 64 KiB)."""
    try:
        with open(path, "rb") as f:
            head = f.read(65536)
    except FileNotFoundError:
        raise DataError(f"{path}: image file not found") from None
    fmt, h, w = header_size(np.frombuffer(head, np.uint8), path)
    return h, w


def check_complete(buf: np.ndarray, fmt: str, path: str | Path) -> None:
    """Refuse a truncated file: a PNG must end with its IEND chunk, a JPEG with EOI."""
    tail = bytes(buf[-64:])
    ok = _PNG_END in tail if fmt == "png" else b"\xff\xd9" in tail
    if not ok:
        raise DataError(f"{path}: truncated {fmt.upper()} file (no end marker); re-download or re-extract it")


def reduce_flag(fmt: str, native_hw: tuple[int, int], out_hw: tuple[int, int] | None) -> tuple[int, int]:
    """``(imread flag, factor)``: the largest JPEG DCT reduction (8, 4, 2) that keeps the
    decoded image at least as large as ``out_hw``; PNG always decodes at full size."""
    if fmt != "jpeg" or out_hw is None:
        return cv2.IMREAD_COLOR, 1
    for f, flag in _REDUCED:
        if out_hw[0] * f <= native_hw[0] and out_hw[1] * f <= native_hw[1]:
            return flag, f
    return cv2.IMREAD_COLOR, 1


def rgb_flag(flag: int) -> int | None:
    """``flag`` (``IMREAD_COLOR`` or ``IMREAD_REDUCED_COLOR_*``) asking for RGB output, or None
    when this OpenCV cannot (before 4.11: decode BGR, then ``cvtColor``)."""
    if _COLOR_RGB is None:
        return None
    return (flag & ~cv2.IMREAD_COLOR) | _COLOR_RGB


def read_rgb(path: str | Path, out_hw: tuple[int, int] | None = None) -> tuple[np.ndarray, tuple[int, int]]:
    """Decode ``path`` to RGB ``uint8 [H, W, 3]`` at ``out_hw`` (``None``: native size).

    Returns the image and the native ``(height, width)``. JPEGs are decoded at 1/2, 1/4 or 1/8
    size when that is still at least ``out_hw`` (libjpeg's DCT-domain scaling, each output pixel
    the average of its 2x2 / 4x4 / 8x8 block's frequencies: the same field of view, pixel edges on
    pixel edges); the rest of the way is an area resize (:func:`area_resize`). The decoder writes
    RGB itself where OpenCV can (:func:`rgb_flag`).
    """
    buf = read_bytes(path)
    fmt, h, w = header_size(buf, path)
    check_complete(buf, fmt, path)
    flag, _ = reduce_flag(fmt, (h, w), out_hw)
    rgb = rgb_flag(flag)
    img = imdecode_checked(buf, flag if rgb is None else rgb, fmt, path)
    if out_hw is not None and img.shape[:2] != tuple(out_hw):  # per-channel: the same before or after
        img = area_resize(img, out_hw)
    return (cv2.cvtColor(img, cv2.COLOR_BGR2RGB) if rgb is None else img), (h, w)


@functools.lru_cache(maxsize=64)
def _area_period(n_in: int, n_out: int) -> np.ndarray | None:
    """The area weights of one period of an ``n_in -> n_out`` downscale, ``float32 [q, p]``
    (``p / q = n_in / n_out`` in lowest terms; row ``j`` is output pixel ``j``'s share of input
    pixels ``0..p-1``: the overlap of ``[i, i + 1)`` with ``[j p / q, (j + 1) p / q)`` divided by
    ``p / q``, as OpenCV's ``INTER_AREA`` weighs them); None when ``p > AREA_MAX_PERIOD``."""
    g = math.gcd(n_in, n_out)
    p, q = n_in // g, n_out // g
    if p > AREA_MAX_PERIOD:
        return None
    wts = np.zeros((q, p), np.float64)
    for j in range(q):  # in units of 1/q input pixel: exact integers
        a, b = j * p, (j + 1) * p
        for i in range(a // q, -(-b // q)):
            wts[j, i] = (min(b, (i + 1) * q) - max(a, i * q)) / p
    return wts.astype(np.float32)


def _area_pass(x: np.ndarray, wts: np.ndarray, group: int = 1) -> np.ndarray:
    """One axis of :func:`area_resize`: ``float32 [n g, M]`` (``n`` pixels of ``g`` consecutive
    rows each) -> ``[n q / p g, M]``, every block of ``p`` pixels to its ``q`` output pixels,
    ``wts [q, p] @ x[block] as [p, g M]`` (a short, wide product, which BLAS runs near memory
    speed). Split over columns so that no single product exceeds ``_AREA_MAX_GEMM``
    multiply-adds (OpenBLAS then stays on the calling thread)."""
    q, p = wts.shape
    n = x.shape[0] // (p * group)
    m = group * x.shape[1]
    blocks = x.reshape(n, p, m)
    step = max(1, _AREA_MAX_GEMM // wts.size)
    if m <= step:
        return np.matmul(wts, blocks).reshape(n * q * group, x.shape[1])
    out = np.empty((n, q, m), np.float32)
    for a in range(0, m, step):
        np.matmul(wts, blocks[:, :, a : a + step], out=out[:, :, a : a + step])
    return out.reshape(n * q * group, x.shape[1])


def _float32(x: np.ndarray) -> np.ndarray:
    """``x.astype(np.float32)`` of a 2-D uint8 array, by OpenCV (a third less CPU than numpy's)."""
    return cv2.add(x, 0, dtype=cv2.CV_32F)


def area_resize(img: np.ndarray, out_hw: tuple[int, int]) -> np.ndarray:
    """``cv2.resize(img, (W, H), interpolation=cv2.INTER_AREA)`` of a ``uint8 [H, W]`` or
    ``[H, W, C]`` image, computed faster where the factor is a short-period fraction.

    A downscale by a non-integer ``p / q`` (VIGOR's 1024 -> 640 after the 1/2 JPEG decode: 8 / 5;
    the tile's 640 -> 512: 5 / 4) has the same weights on every block of ``p`` input pixels, so
    each axis is one matrix product ``[q, p] @ [p, M]`` per block (:func:`_area_pass`): first the
    vertical pass on the ``[H, W C]`` rows, then the horizontal one as a vertical pass of the
    transposed ``[W C, H]`` plane (``cv2.transpose``: rows ``(x, c)``, so a block of ``p`` columns
    is ``p C`` consecutive rows), in float32 as OpenCV, rounded half to even and saturated once at
    the end (``cv2.convertScaleAbs``: OpenCV's ``saturate_cast``, the same as ``np.rint`` + clip)
    and transposed back. The output covers the same field of view (output pixel ``j`` spans input
    ``[j s, (j + 1) s)``, ``s = p / q``) and equals OpenCV's up to float summation order (at most
    1 level; ``tests/test_data_io.py``). At VIGOR's factors it is the exactly rounded area
    average (8 / 5: every weight and partial sum is a multiple of 1/64, exact in float32; 5 / 4:
    the exact value is a multiple of 1/25, never within float error of a rounding tie).
    Integer factors (OpenCV's exact integer fast path), upscales, periods longer than
    ``AREA_MAX_PERIOD`` and other dtypes go to ``cv2.resize`` itself.
    """
    h, w = img.shape[:2]
    oh, ow = int(out_hw[0]), int(out_hw[1])
    if (h, w) == (oh, ow):
        return img
    c = img.shape[2] if img.ndim == 3 else 1
    wy = _area_period(h, oh) if oh < h else None
    wx = _area_period(w, ow) if ow < w else None
    fast = (img.dtype == np.uint8 and oh <= h and ow <= w and not (h % oh == 0 and w % ow == 0)
            and (oh == h or (wy is not None and wy.size * w * c <= _AREA_MAX_GEMM))
            and (ow == w or wx is not None))
    if not fast:
        return cv2.resize(img, (ow, oh), interpolation=cv2.INTER_AREA)
    qy, py = wy.shape if oh != h else (1, 1)
    step = max(py, _AREA_STRIP_ROWS // py * py)  # input rows per strip: whole blocks
    plane, out = img.reshape(h, w * c), np.empty((oh, ow * c), np.uint8)
    for r0 in range(0, h, step):  # strips, so that a strip's passes stay in the core's cache
        x = plane[r0 : r0 + step]
        o0, o1 = r0 // py * qy, (r0 + x.shape[0]) // py * qy
        if oh != h:
            x = _area_pass(_float32(x), wy)  # [strip rows q / p, W C]
            x = cv2.transpose(x) if ow != w else x
        else:  # horizontal only: transpose the uint8 rows (a quarter of the bytes)
            x = _float32(cv2.transpose(x))
        if ow != w:  # [W C, n] -> [ow C, n]: a block of p columns is p C consecutive rows
            x = cv2.transpose(cv2.convertScaleAbs(_area_pass(x, wx, c)))
        else:
            x = cv2.convertScaleAbs(x)
        out[o0:o1] = x  # convertScaleAbs: round half to even and saturate, as saturate_cast
    return out.reshape((oh, ow, c) if img.ndim == 3 else (oh, ow))


def verify_image(path: str | Path, decode: bool = True) -> tuple[int, int]:
    """Cheap readability check: header, end marker and (``decode``) a 1/8-size JPEG decode or a
    full PNG decode. Returns the native ``(height, width)``; raises :class:`DataError`."""
    buf = read_bytes(path)
    fmt, h, w = header_size(buf, path)
    check_complete(buf, fmt, path)
    if decode:
        flag = cv2.IMREAD_REDUCED_COLOR_8 if fmt == "jpeg" else cv2.IMREAD_UNCHANGED
        imdecode_checked(buf, flag, fmt, path)
    return h, w


def to_chw_float(img: np.ndarray):
    """``uint8 [H, W, 3]`` -> ``torch.float32 [3, H, W]`` in ``[0, 1]``."""
    import torch

    return torch.from_numpy(np.ascontiguousarray(img)).permute(2, 0, 1).float().div_(255.0)


def resize_map(arr: np.ndarray, out_hw: tuple[int, int], kind: str) -> np.ndarray:
    """Resize a target map ``[H, W]`` or ``[C, H, W]`` to ``out_hw``.

    ``kind``: ``nearest`` (masks and depth: no invented values across edges, pixel-centre
    consistent ``INTER_NEAREST_EXACT``), ``area`` (continuous values and soft classes; returns
    float32, except below). A ``[C, H, W]`` map that shrinks (or keeps its size) is area-averaged
    by torch in its own layout and dtype and returned in that dtype (a float16 soft-class map
    stays float16; ``collate`` makes the batch float32): no channel-last copy, no float32 copy.
    """
    interp = {"nearest": cv2.INTER_NEAREST_EXACT, "area": cv2.INTER_AREA}[kind]
    if kind == "area":
        if arr.ndim == 3 and arr.shape[1] >= out_hw[0] and arr.shape[2] >= out_hw[1]:
            return _area_chw(arr, out_hw)
        arr = arr.astype(np.float32, copy=False)
    if arr.shape[-2:] == tuple(out_hw):
        return arr
    if arr.ndim == 2:
        return cv2.resize(arr, (out_hw[1], out_hw[0]), interpolation=interp)
    hwc = np.ascontiguousarray(np.moveaxis(arr, 0, -1))
    out = cv2.resize(hwc, (out_hw[1], out_hw[0]), interpolation=interp)
    if out.ndim == 2:
        out = out[..., None]
    return np.ascontiguousarray(np.moveaxis(out, -1, 0))


def _area_chw(arr: np.ndarray, out_hw: tuple[int, int]) -> np.ndarray:
    import torch

    t = torch.from_numpy(np.ascontiguousarray(arr))[None]
    if tuple(arr.shape[1:]) != tuple(out_hw):
        t = torch.nn.functional.adaptive_avg_pool2d(t, out_hw)
    return t[0].numpy()


def before_fork(num_workers: int) -> None:
    """Call in the parent before starting DataLoader workers.

    A forked child that reconfigures an OpenCV thread pool inherited from its parent (our
    :func:`worker_init` sets one thread per worker) deadlocks; it happens whenever the parent
    used OpenCV's pool first (e.g. generating the synthetic set in the same process). Making the
    parent single-threaded for OpenCV before the fork avoids it; with workers, the parent does no
    decoding anyway.
    """
    if num_workers > 0:
        cv2.setNumThreads(1)


# glibc malloc settings of the loading processes (tune_malloc; docs/performance.md)
MALLOC_MMAP_THRESHOLD = 32 << 20  # glibc's largest M_MMAP_THRESHOLD on 64-bit systems
MALLOC_TRIM_THRESHOLD = 256 << 20
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3  # glibc's mallopt parameter numbers (malloc.h)
_malloc_tuned: bool | None = None


def tune_malloc() -> bool:
    """Keep the loader's per-sample buffers in the heap (glibc only; idempotent; returns whether
    the settings are in force).

    A sample allocates and frees a dozen 0.2-3 MB arrays (decoded images, area-resize planes,
    target maps, the batch). With glibc's defaults, an allocation above the (dynamic) mmap
    threshold is a fresh ``mmap`` whose pages fault in again, and freed memory at the top of the
    heap is trimmed and faulted back. ``M_MMAP_THRESHOLD`` = 32 MB (glibc's maximum) and
    ``M_TRIM_THRESHOLD`` = 256 MB keep those buffers in the heap and reuse them, at the cost of up
    to ``MALLOC_TRIM_THRESHOLD`` of freed memory kept by each loading process. Measured
    (``bench_loader.py``'s ``sys ms``, ``vigor+targets`` at ``resized_cache=targets``): 1.12 ->
    0.67 ms of system time per sample, against ~20 ms of user time (docs/performance.md).
    ``GEOSEM_MALLOC_TUNING=0`` leaves the C library as it is (also what happens off glibc)."""
    global _malloc_tuned
    if _malloc_tuned is not None:
        return _malloc_tuned
    _malloc_tuned = False
    if os.environ.get("GEOSEM_MALLOC_TUNING", "1").strip().lower() in ("0", "false", "no", "off"):
        return False
    try:
        import ctypes

        libc = ctypes.CDLL(None)
        if not hasattr(libc, "gnu_get_libc_version") or not hasattr(libc, "mallopt"):
            return False
        ok = libc.mallopt(_M_MMAP_THRESHOLD, MALLOC_MMAP_THRESHOLD) == 1
        ok = libc.mallopt(_M_TRIM_THRESHOLD, MALLOC_TRIM_THRESHOLD) == 1 and ok
    except (OSError, AttributeError):
        return False
    _malloc_tuned = ok
    return ok


def worker_init(worker_id: int = 0) -> None:
    """DataLoader ``worker_init_fn``: one OpenCV and one torch thread per worker (parallelism
    comes from the workers; nested thread pools only oversubscribe the cores) and the loader's
    malloc settings (:func:`tune_malloc`)."""
    import torch

    cv2.setNumThreads(1)
    torch.set_num_threads(1)
    tune_malloc()
