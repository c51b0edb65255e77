"""Resized-sample cache: each image and its pseudo-targets, decoded and resized to the model's
input size once, in one safetensors file per image (``data.resized_cache``).

The loader's per-sample work without it is decode + area-resize of the image and read +
resize of every target map from the stored resolution (on the synthetic ``bench`` set the
ground semantics alone are a ``[3, 1024, 2048]`` area average per sample). The cached file
holds exactly what that work produces, **before** the per-sample augmentation (panorama roll,
tile warp), so a sample built from it is bit-identical to one built without it.

Layout: ``<resized_dir>/<view>_<H>x<W>/<image rel path without extension>.safetensors``
(``view`` ``grd`` / ``sat``, ``H x W`` the input size; ``resized_dir`` defaults to
``<targets_dir>/resized``). Tensors: ``rgb`` uint8 ``[H, W, 3]`` and ``native_hw`` int64 ``[2]``
(mode ``all``), and the ``tgt_*`` keys of docs/contracts.md at the input size, unrolled and
unwarped (``tgt_grd_depth_valid`` as uint8; a soft-class map as float16 when that is lossless).

Provenance and staleness: the metadata ``stamp`` records ``RESIZED_VERSION``, the input size,
``(bytes, mtime_ns)`` of the source image (when ``rgb`` is stored) and, per target kind, the
target file's ``(bytes, mtime_ns)`` and ``config_hash``. On every read the stamp is compared with
``os.stat`` of those files and with each kind's manifest hash, and each array read with its
content checksum in the metadata ``checksum`` (:func:`array_checksum`: a flipped byte, a torn
write; two 64-bit Fletcher sums, which detect every change confined to 8 consecutive bytes,
i.e. every flipped byte and every error burst up to 57 bits, at a third of the CPU of the
CRC-32 used before and a tenth of the SHA-256 before that; it guards against corruption, not
tampering); a file that differs in anything (or lacks a needed kind, or cannot be read) is
never used: the sample is rebuilt from the sources (which raises the usual missing /
foreign-target errors) and the file rewritten atomically. Bump ``RESIZED_VERSION`` whenever
the loader's decode or resize code changes its output.
"""

from __future__ import annotations

import json
import logging
import math
import os
from pathlib import Path

import numpy as np

from geosem.data import targets

log = logging.getLogger(__name__)

RESIZED_VERSION = "4"  # 2: content SHA-256 per array; 3: CRC-32 per array; 4: Fletcher-64 sums
MODES = ("off", "targets", "all")  # off: no cache; targets: targets only; all: images and targets
VIEW_KINDS = {"grd": ("grd_depth", "grd_sem"), "sat": ("sat_height", "sat_sem")}
KIND_KEYS = {  # target kind -> the sample keys it produces
    "grd_depth": ("tgt_grd_depth", "tgt_grd_depth_valid"),
    "grd_sem": ("tgt_grd_sem",),
    "sat_height": ("tgt_sat_height",),
    "sat_sem": ("tgt_sat_sem",),
}
IMAGE_KEYS = ("rgb", "native_hw")


def check_mode(mode: str) -> str:
    if mode not in MODES:
        raise ValueError(f"data.resized_cache must be one of {', '.join(MODES)}; got {mode!r}")
    return mode


def cache_path(cache_dir: str | os.PathLike, view: str, hw: tuple[int, int], rel: str) -> Path:
    """``<cache_dir>/<view>_<H>x<W>/<rel without extension>.safetensors``."""
    if view not in VIEW_KINDS:
        raise ValueError(f"unknown view {view!r}; known: {', '.join(VIEW_KINDS)}")
    stem, _ = os.path.splitext(Path(rel).as_posix())
    return Path(cache_dir) / f"{view}_{int(hw[0])}x{int(hw[1])}" / (stem + targets.SUFFIX)


def _stat(path: Path) -> list[int] | None:
    try:
        st = os.stat(path)
    except OSError:
        return None
    return [int(st.st_size), int(st.st_mtime_ns)]


def _file_hash(path: Path) -> str:
    try:
        return targets._read_meta(path).get("config_hash", "")
    except Exception:  # missing or unreadable: the uncached read that follows reports it
        return ""


def compact(key: str, arr: np.ndarray) -> np.ndarray:
    """The array as stored: float16 for a float32 soft-class map that round-trips exactly,
    uint8 for a boolean mask; everything else unchanged. (The loader's augmentation converts
    every target to its sample dtype, so both forms give the same sample.)"""
    if arr.dtype == np.bool_:
        return arr.astype(np.uint8)
    if key in ("tgt_grd_sem", "tgt_sat_sem") and arr.dtype == np.float32:
        half = arr.astype(np.float16)
        if np.array_equal(half.astype(np.float32), arr):
            return half
    return arr


_SUM_ROW = 512  # 64-bit words per row of array_checksum's word matrix (4 KiB)
_SUM_POS = np.arange(1, _SUM_ROW + 1, dtype=np.uint64)
_MASK64 = (1 << 64) - 1


def array_checksum(arr: np.ndarray) -> str:
    """The content checksum of an array (in a cached file's metadata): a CRC-32 of its dtype and
    shape, and two sums over its bytes read as little-endian 64-bit words ``w_i`` (zero-padded to
    whole words), ``s1 = sum w_i`` and ``s2 = sum (i + 1) w_i`` mod 2^64 (Fletcher's two sums).

    Any change confined to 8 consecutive bytes changes ``s1``: it changes one word, or two
    adjacent ones, the high ``8 - m`` bytes of the first by ``e 2^(8m)`` (``|e| < 2^(64 - 8m)``)
    and the low ``m`` bytes of the next by ``d`` (``|d| < 2^(8m)``), and ``e 2^(8m) + d = 0 mod
    2^64`` forces ``d = 0``, then ``e = 0``. So every flipped byte (or bit) and every error
    burst up to 57 bits is detected (CRC-32: up to 32 bits); ``s2`` also catches moved or swapped
    words and blocks. Unlike CRC-32 the sums miss some double-bit errors (the same bit of two
    words flipped in opposite directions, at a distance divisible by ``2^(64 - bit)``: about 1 in
    5,000 random ones); this guards against corruption, not tampering. Reads the array in place
    (two numpy reductions at memory speed: about a quarter of ``zlib.crc32``'s CPU), no copy but
    the last partial 4 KiB row."""
    import zlib

    a = np.ascontiguousarray(arr)
    b = a.reshape(-1).view(np.uint8)
    row = 8 * _SUM_ROW
    full = b.size // row
    s1 = s2 = 0
    if full:
        w = b[: full * row].view("<u8").reshape(full, _SUM_ROW)
        cols, rows = w.sum(axis=0), w.sum(axis=1)  # uint64 arithmetic wraps: mod 2^64
        s1 = int(rows.sum())  # s2: word i = 512 k + r weighs (r + 1) + 512 k
        s2 = int(_SUM_POS @ cols) + _SUM_ROW * int(np.arange(full, dtype=np.uint64) @ rows)
    if full * row < b.size:
        tail = np.zeros(row, np.uint8)
        tail[: b.size - full * row] = b[full * row :]
        wt = tail.view("<u8")
        t1 = int(wt.sum())
        s1 += t1
        s2 += int(wt @ _SUM_POS) + _SUM_ROW * full * t1
    head = zlib.crc32(f"{a.dtype.str}{a.shape}".encode())
    return f"{head:08x}{s1 & _MASK64:016x}{s2 & _MASK64:016x}"


_ST_DTYPES = {"BOOL": np.bool_, "U8": np.uint8, "I8": np.int8, "U16": np.uint16, "I16": np.int16,
              "F16": np.float16, "U32": np.uint32, "I32": np.int32, "F32": np.float32, "U64": np.uint64,
              "I64": np.int64, "F64": np.float64}


def read_safetensors(path: str | os.PathLike, keys) -> tuple[dict[str, str], dict[str, np.ndarray]]:
    """``(metadata, {key: array})`` of a safetensors file in one read: the arrays are views of
    the file's bytes (no copy per tensor; safetensors' own reader maps the file and copies each
    one). Anything that does not fit the format (header length, offsets, a size that does not
    match the shape, an unknown dtype, a missing key) raises ``ValueError``."""
    buf = np.fromfile(path, dtype=np.uint8)
    if buf.size < 8:
        raise ValueError(f"{path}: {buf.size} bytes, too short for a safetensors header")
    n = int.from_bytes(buf[:8].tobytes(), "little")
    if n > buf.size - 8:
        raise ValueError(f"{path}: header of {n} bytes in a {buf.size}-byte file")
    head = json.loads(buf[8 : 8 + n].tobytes())
    meta, data = head.pop("__metadata__", None) or {}, buf[8 + n :]
    out = {}
    for k in keys:
        spec = head[k]
        dtype = np.dtype(_ST_DTYPES[spec["dtype"]])
        (a, b), shape = spec["data_offsets"], [int(v) for v in spec["shape"]]
        if not 0 <= a <= b <= data.size or b - a != dtype.itemsize * math.prod(shape):
            raise ValueError(f"{path}: tensor {k!r} at bytes [{a}, {b}) does not hold {shape} {dtype}")
        arr = data[a:b].view(dtype).reshape(shape)
        out[k] = arr if (8 + n + a) % dtype.itemsize == 0 else arr.copy()  # keep arrays aligned
    return meta, out


class ResizedCache:
    """Read / write resized views of one dataset (see the module docstring).

    ``targets_dir``: the pseudo-target cache the targets come from; ``allow_foreign``: as
    ``data.allow_foreign_targets`` (a stored hash then need not match the manifest's).
    """

    def __init__(self, cache_dir, targets_dir, mode: str, allow_foreign: bool = False):
        self.cache_dir = Path(cache_dir)
        self.targets_dir = Path(targets_dir)
        self.mode = check_mode(mode)
        self.allow_foreign = bool(allow_foreign)
        self.writable = True
        self._manifest_hash: dict[str, str | None] = {}

    @property
    def images(self) -> bool:
        return self.mode == "all"

    def manifest_hash(self, kind: str) -> str | None:
        """The kind's manifest ``config_hash`` (None without a manifest), read once per process."""
        if kind not in self._manifest_hash:
            man = targets.read_manifest(self.targets_dir, kind, missing_ok=True)
            self._manifest_hash[kind] = None if man is None else man["config_hash"]
        return self._manifest_hash[kind]

    def _kind_stamp(self, kind: str, rel: str) -> list[int] | None:
        return _stat(targets.target_path(self.targets_dir, kind, rel))

    def _fresh(self, stamp: dict, image: Path | None, kinds, rel: str) -> bool:
        if stamp.get("version") != RESIZED_VERSION:
            return False
        if image is not None and (stamp.get("image") is None or stamp["image"] != _stat(image)):
            return False
        for kind in kinds:
            got = stamp.get("kinds", {}).get(kind)
            if got is None or got[:2] != self._kind_stamp(kind, rel):
                return False
            want = self.manifest_hash(kind)
            if want is not None and got[2] != want and not self.allow_foreign:
                return False
        return True

    def read(self, view: str, hw, rel: str, image: Path | None, kinds, keys) -> dict | None:
        """The arrays ``keys`` of a fresh cached view, or None (missing, stale or unreadable).

        ``image``: the source image path when the image is part of what is checked (mode
        ``all``); ``kinds``: the target kinds that must be present and fresh.
        """
        path = cache_path(self.cache_dir, view, hw, rel)
        try:
            meta, got = read_safetensors(path, keys)
            stamp = json.loads(meta.get("stamp", "{}"))
            if stamp.get("hw") != [int(hw[0]), int(hw[1])] or not self._fresh(stamp, image, kinds, rel):
                return None
            sums = json.loads(meta.get("checksum", "{}"))
        except Exception:  # missing, truncated or foreign file: rebuild it
            return None
        bad = [k for k in keys if sums.get(k) != array_checksum(got[k])]
        if bad:  # a flipped byte (or a file written before the checksums): rebuild it
            log.warning("resized cache %s: content of %s does not match its checksum; rebuilding it", path,
                        ", ".join(bad))
            return None
        return got

    def stamp(self, hw, rel: str, image: Path | None, kinds) -> dict:
        """The stamp of the current sources; take it *before* reading them, so a source that
        changes in between leaves an older stamp (the file is then rebuilt on its next read)."""
        out = {"version": RESIZED_VERSION, "hw": [int(hw[0]), int(hw[1])], "image": None, "kinds": {}}
        if image is not None:
            out["image"] = _stat(image)
        for kind in kinds:
            path = targets.target_path(self.targets_dir, kind, rel)
            out["kinds"][kind] = [*(_stat(path) or [0, 0]), _file_hash(path)]
        return out

    def write(self, view: str, hw, rel: str, arrays: dict[str, np.ndarray], stamp: dict) -> None:
        """Store a view atomically; a read-only cache folder only logs a warning (once)."""
        from safetensors.numpy import save_file

        if not self.writable:
            return
        path = cache_path(self.cache_dir, view, hw, rel)
        data = {k: np.ascontiguousarray(compact(k, v)) for k, v in arrays.items()}
        meta = {"stamp": json.dumps(stamp, sort_keys=True),
                "checksum": json.dumps({k: array_checksum(v) for k, v in data.items()}, sort_keys=True)}
        try:
            targets._atomic_write(path, lambda tmp: save_file(data, tmp, metadata=meta))
        except OSError as e:
            self.writable = False
            log.warning("resized cache %s is not writable (%s); loading without it", self.cache_dir, e)
