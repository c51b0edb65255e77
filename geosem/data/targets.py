"""Pseudo-target cache: one safetensors file per image and target kind, with provenance.

Layout (``docs/contracts.md``, "Pseudo-target cache"): the target of image ``<root>/<rel>.<ext>``
is ``<targets_dir>/<kind>/<rel>.safetensors``; ``<targets_dir>/<kind>/manifest.json`` records
the provenance shared by the files of that kind. Every file also carries its provenance and
``config_hash`` in its safetensors metadata, so a file made by another producer configuration
is recognised and refused (unless ``allow_foreign``). Writes are atomic: a temporary file in
the same folder is renamed over the target with ``os.replace``, so a killed write never leaves
a half-written target under the real name (the stray temporary ``.*.tmp`` file is ignored).
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

# kind -> tensor name -> (dtype, shape description); every file of a kind has exactly these
TARGET_KINDS: dict[str, dict[str, tuple[str, str]]] = {
    "grd_depth": {
        "depth_m": ("float32", "[H, W]"),
        "valid": ("uint8", "[H, W]"),
        "scale": ("float32", "[1]"),
    },
    "sat_height": {"height": ("float32", "[H, W]"), "raw_percentiles": ("float32", "[5]")},
    "grd_sem": {"probs": ("float16", "[3, H, W]")},
    "sat_sem": {"probs": ("float16", "[3, H, W]")},
}
_NDIM = {"[H, W]": 2, "[1]": 1, "[5]": 1, "[3, H, W]": 3}
_FIXED_SHAPE = {"[1]": (1,), "[5]": (5,)}
MANIFEST = "manifest.json"
SUFFIX = ".safetensors"
# the command that produces each kind, named in the error for a missing file
PRODUCER_COMMANDS = {
    "synthetic-exact": "geosem synth --preset <preset> --out <dir>",
    "synthetic-teacher-like": "geosem synth --preset <preset> --out <dir> --teacher-like",
    "teacher": "geosem targets --kind {kind} (see docs/teachers.md)",
}


@dataclass
class Provenance:
    """Who made a target and how; :meth:`config_hash` identifies the configuration."""

    producer: str  # e.g. synthetic-exact, da2-spherevit, depth-anything-v2, sam3
    producer_version: str  # code / model version string
    input_size: list[int]  # [H, W] the producer saw
    weights_sha256: str = ""  # hash of the weights file ("" for weight-free producers)
    prompts: dict | None = None  # text prompts per class (SAM3) or None
    extra: dict = field(default_factory=dict)  # any other setting that changes the output

    def to_dict(self) -> dict:
        d = asdict(self)
        d["input_size"] = [int(v) for v in self.input_size]
        return d

    def config_hash(self) -> str:
        """Stable 16-hex-digit hash of the canonical JSON of every field."""
        blob = json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(blob.encode("utf-8")).hexdigest()[:16]

    @classmethod
    def from_dict(cls, d: dict, where: str = "provenance") -> Provenance:
        names = {"producer", "producer_version", "input_size", "weights_sha256", "prompts", "extra"}
        unknown = set(d) - names
        missing = {"producer", "producer_version", "input_size"} - set(d)
        if unknown or missing:
            raise ValueError(
                f"{where}: bad provenance keys (unknown {sorted(unknown)}, missing {sorted(missing)}); "
                f"expected {sorted(names)}"
            )
        return cls(**{k: d[k] for k in names if k in d})

    def differences(self, other: Provenance) -> list[str]:
        """Fields that differ, as ``'field: mine != theirs'`` strings."""
        a, b = self.to_dict(), other.to_dict()
        return [f"{k}: {a[k]!r} != {b[k]!r}" for k in a if a[k] != b[k]]


SYNTHETIC_TARGET_DIRS = {"exact": "targets", "teacher_like": "targets_teacher_like"}


def default_targets_dir(cfg_data, root: str | os.PathLike) -> Path:
    """``data.targets_dir`` when set, else ``<root>/<folder of data.synthetic_targets>``."""
    if cfg_data.targets_dir:
        return Path(cfg_data.targets_dir)
    mode = str(getattr(cfg_data, "synthetic_targets", "exact"))
    if mode not in SYNTHETIC_TARGET_DIRS:
        known = ", ".join(SYNTHETIC_TARGET_DIRS)
        raise ValueError(f"unknown data.synthetic_targets {mode!r}; known: {known}")
    return Path(root) / SYNTHETIC_TARGET_DIRS[mode]


def _check_kind(kind: str) -> None:
    if kind not in TARGET_KINDS:
        raise ValueError(f"unknown target kind {kind!r}; known: {', '.join(TARGET_KINDS)}")


def target_path(targets_dir: str | os.PathLike, kind: str, image_relpath: str) -> Path:
    """``<targets_dir>/<kind>/<rel without extension>.safetensors``."""
    _check_kind(kind)
    rel = Path(image_relpath)
    if rel.is_absolute() or ".." in rel.parts:
        raise ValueError(f"image_relpath must be relative to the dataset root, got {image_relpath!r}")
    stem, _ = os.path.splitext(rel.as_posix())
    return Path(targets_dir) / kind / (stem + SUFFIX)


def _check_tensors(kind: str, tensors: dict[str, np.ndarray], where: str) -> None:
    spec = TARGET_KINDS[kind]
    if set(tensors) != set(spec):
        raise ValueError(f"{where}: kind {kind} needs tensors {sorted(spec)}, got {sorted(tensors)}")
    for name, (dtype, shape) in spec.items():
        t = tensors[name]
        if not isinstance(t, np.ndarray) or t.dtype != np.dtype(dtype) or t.ndim != _NDIM[shape]:
            got = f"{getattr(t, 'dtype', type(t).__name__)} {getattr(t, 'shape', '')}"
            raise ValueError(f"{where}: tensor {name!r} must be {dtype} {shape}, got {got}")
        if shape in _FIXED_SHAPE and t.shape != _FIXED_SHAPE[shape]:
            raise ValueError(f"{where}: tensor {name!r} must have shape {shape}, got {t.shape}")
        if shape == "[3, H, W]" and t.shape[0] != 3:
            raise ValueError(f"{where}: tensor {name!r} must have 3 class channels, got {t.shape}")


def _umask() -> int:
    """The process umask, read without changing it (``os.umask`` sets it while reading)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _atomic_write(path: Path, write) -> None:
    """Call ``write(tmp_path)`` on a temporary file in ``path``'s folder, then rename it.

    The file gets the mode an ordinary ``open()`` would give it (``0o666 & ~umask``), not
    ``mkstemp``'s 0600: a shared data cache must be readable by the other users of the data.
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix="." + path.name + ".", suffix=".tmp")
    os.close(fd)
    try:
        write(tmp)
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_target(
    targets_dir: str | os.PathLike,
    kind: str,
    image_relpath: str,
    tensors: dict[str, np.ndarray],
    prov: Provenance,
) -> Path:
    """Write one target file atomically; returns its path."""
    from safetensors.numpy import save_file

    path = target_path(targets_dir, kind, image_relpath)
    _check_tensors(kind, tensors, str(path))
    meta = {
        "kind": kind,
        "provenance": json.dumps(prov.to_dict(), sort_keys=True),
        "config_hash": prov.config_hash(),
    }
    arrays = {k: np.ascontiguousarray(v) for k, v in tensors.items()}
    _atomic_write(path, lambda tmp: save_file(arrays, tmp, metadata=meta))
    return path


def _read_meta(path: Path) -> dict[str, str]:
    from safetensors import safe_open

    with safe_open(str(path), framework="np") as f:
        return f.metadata() or {}


def _missing_message(path: Path, kind: str, image_relpath: str, manifest: dict | None) -> str:
    producer = (manifest or {}).get("provenance", {}).get("producer", "")
    if producer in PRODUCER_COMMANDS:
        how = PRODUCER_COMMANDS[producer].format(kind=kind)
    else:
        how = " or ".join(c.format(kind=kind) for c in PRODUCER_COMMANDS.values())
    return f"missing {kind} target {path} for image {image_relpath!r}; make it with `{how}`"


def _expected(targets_dir, kind, expect_hash) -> tuple[str | None, Provenance | None, dict | None]:
    """The hash (and provenance, when known) a file must match, and the manifest if any."""
    manifest = read_manifest(targets_dir, kind, missing_ok=True)
    if isinstance(expect_hash, Provenance):
        return expect_hash.config_hash(), expect_hash, manifest
    if expect_hash is not None:
        mprov = None
        if manifest is not None and manifest["config_hash"] == expect_hash:
            mprov = Provenance.from_dict(manifest["provenance"])
        return expect_hash, mprov, manifest
    if manifest is not None:
        return manifest["config_hash"], Provenance.from_dict(manifest["provenance"]), manifest
    return None, None, None


def read_target(
    targets_dir: str | os.PathLike,
    kind: str,
    image_relpath: str,
    expect_hash: str | Provenance | None = None,
    allow_foreign: bool = False,
) -> dict[str, np.ndarray]:
    """Read one target file, refusing one whose ``config_hash`` differs from the expected one.

    The expected hash is ``expect_hash`` (a hash string or a :class:`Provenance`) or, when
    ``None``, the manifest's; with neither, any provenance is accepted.
    """
    from safetensors.numpy import load_file

    path = target_path(targets_dir, kind, image_relpath)
    want_hash, want_prov, manifest = _expected(targets_dir, kind, expect_hash)
    if not path.is_file():
        raise FileNotFoundError(_missing_message(path, kind, image_relpath, manifest))
    try:
        meta = _read_meta(path)
    except Exception as e:  # safetensors' SafetensorError / OSError: truncated or not safetensors
        raise _unreadable(path, e) from None
    got_hash = meta.get("config_hash", "")
    if want_hash is not None and got_hash != want_hash and not allow_foreign:
        raise ValueError(_foreign_message(path, meta, want_hash, want_prov))
    try:
        tensors = load_file(str(path))
    except Exception as e:
        raise _unreadable(path, e) from None
    from geosem.data.io import DataError

    try:
        _check_tensors(kind, tensors, str(path))
    except ValueError as e:
        raise DataError(str(e)) from None
    check_values(kind, tensors, str(path))
    return tensors


def _unreadable(path: Path, e: Exception):
    from geosem.data.io import DataError

    return DataError(f"{path}: unreadable target file, truncated or damaged ({type(e).__name__}: {e}); "
                     f"regenerate it")


# value ranges of each kind's tensors: (finite required, lower bound, upper bound)
VALUE_RANGES: dict[str, dict[str, tuple[float, float]]] = {
    "grd_depth": {"depth_m": (0.0, float("inf")), "valid": (0.0, 1.0), "scale": (0.0, float("inf"))},
    "sat_height": {"height": (-float("inf"), float("inf")), "raw_percentiles": (-float("inf"), float("inf"))},
    "grd_sem": {"probs": (0.0, 1.0)},
    "sat_sem": {"probs": (0.0, 1.0)},
}
_PROB_TOL = 1e-3  # float16 rounding of a probability


def check_values(kind: str, tensors: dict[str, np.ndarray], where: str) -> None:
    """A DataError naming ``where`` for NaN / Inf or out-of-range values (vectorised: cheap next
    to the read). Every pixel counts, invalid ones too: the loader multiplies depth by the mask,
    and ``NaN * 0`` is NaN (the producers write 0 there)."""
    from geosem.data.io import DataError

    for name, (lo, hi) in VALUE_RANGES[kind].items():
        arr = np.asarray(tensors[name], dtype=np.float32)
        if arr.size == 0:
            continue
        bad = ~np.isfinite(arr)
        if bad.any():
            raise DataError(f"{where}: tensor {name!r} has {int(bad.sum())} non-finite value(s) (NaN / Inf); "
                            f"regenerate the target")
        tol = _PROB_TOL if name == "probs" else 0.0
        amin, amax = float(arr.min()), float(arr.max())
        if amin < lo - tol or amax > hi + tol:
            raise DataError(f"{where}: tensor {name!r} has values in [{amin:.4g}, {amax:.4g}], expected "
                            f"[{lo:g}, {hi:g}]; regenerate the target")


def read_target_provenance(targets_dir: str | os.PathLike, kind: str, image_relpath: str) -> Provenance:
    """The provenance stored in one target file's metadata."""
    path = target_path(targets_dir, kind, image_relpath)
    if not path.is_file():
        raise FileNotFoundError(_missing_message(path, kind, image_relpath, None))
    return Provenance.from_dict(json.loads(_read_meta(path)["provenance"]), where=str(path))


def _foreign_message(path: Path, meta: dict, want_hash: str, want_prov: Provenance | None) -> str:
    msg = f"foreign target {path}: config_hash {meta.get('config_hash', '<none>')} != expected {want_hash}"
    try:
        got = Provenance.from_dict(json.loads(meta["provenance"]), where=str(path))
    except (KeyError, ValueError):
        return msg + " (file has no readable provenance)"
    if want_prov is not None:
        msg += "; differing fields (file vs expected): " + "; ".join(got.differences(want_prov))
    else:
        msg += f"; file provenance: {got.to_dict()}"
    return msg + " (set data.allow_foreign_targets=true to load it anyway, or regenerate the targets)"


def has_target(
    targets_dir: str | os.PathLike, kind: str, image_relpath: str, expect_hash: str | Provenance
) -> bool:
    """True when the target file exists and carries ``expect_hash`` (used to resume a run)."""
    want = expect_hash.config_hash() if isinstance(expect_hash, Provenance) else expect_hash
    path = target_path(targets_dir, kind, image_relpath)
    if not path.is_file():
        return False
    try:
        return _read_meta(path).get("config_hash") == want
    except Exception:  # a corrupt / truncated file is not a target
        return False


def count_targets(targets_dir: str | os.PathLike, kind: str) -> int:
    """Number of target files of ``kind`` (temporary files excluded)."""
    _check_kind(kind)
    root = Path(targets_dir) / kind
    return sum(1 for p in root.rglob("*" + SUFFIX) if not p.name.startswith(".")) if root.is_dir() else 0


def write_manifest(
    targets_dir: str | os.PathLike, kind: str, prov: Provenance, n_files: int | None = None
) -> Path:
    """Write ``<targets_dir>/<kind>/manifest.json`` atomically (``n_files`` counted when None)."""
    _check_kind(kind)
    path = Path(targets_dir) / kind / MANIFEST
    data = {
        "kind": kind,
        "provenance": prov.to_dict(),
        "config_hash": prov.config_hash(),
        "n_files": count_targets(targets_dir, kind) if n_files is None else int(n_files),
    }
    text = json.dumps(data, indent=2, sort_keys=True) + "\n"
    _atomic_write(path, lambda tmp: Path(tmp).write_text(text, encoding="utf-8"))
    return path


def read_manifest(targets_dir: str | os.PathLike, kind: str, missing_ok: bool = False) -> dict | None:
    """The manifest dict (``kind``, ``provenance``, ``config_hash``, ``n_files``)."""
    _check_kind(kind)
    path = Path(targets_dir) / kind / MANIFEST
    if not path.is_file():
        if missing_ok:
            return None
        raise FileNotFoundError(f"missing target manifest {path}; produce the {kind} targets first")
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not valid JSON ({e})") from e
    for key in ("kind", "provenance", "config_hash", "n_files"):
        if key not in data:
            raise ValueError(f"{path}: missing key {key!r}")
    Provenance.from_dict(data["provenance"], where=str(path))
    return data
