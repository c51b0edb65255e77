"""Local weights: existence checks, config checks and cached SHA-256 checksums.

Weights never come from the network: every teacher loads from a local folder or file given by
``--weights``. The checksum recorded in the target provenance is the SHA-256 of the weight
files (sorted by name, each hashed with its relative name). Hashing multi-GB files on every run
would be slow, so digests are cached in ``$GEOSEM_CACHE/weights_sha256.json`` (default
``~/.cache/geosem``) keyed by absolute path, mtime and size: a re-run re-hashes only files that
changed.
"""

from __future__ import annotations

import hashlib
import importlib.util
import json
import os
from pathlib import Path

WEIGHT_SUFFIXES = (".safetensors", ".bin", ".pt", ".pth", ".ckpt")
MODELS_EXTRA = "pip install 'geosem[models]'"


def _installed(package: str) -> bool:
    return importlib.util.find_spec(package) is not None


def require_transformers(teacher: str) -> None:
    """Raise ImportError with the install command when transformers is missing."""
    if not _installed("transformers"):
        raise ImportError(f"teacher {teacher!r} needs the 'transformers' package (>= 5), which is not "
                          f"installed; install it with `{MODELS_EXTRA}`")


def require_path(path: str, teacher: str, what: str = "weights", hint: str = "") -> Path:
    """The path as a Path, or FileNotFoundError naming the teacher and how to provide it."""
    if not path:
        raise FileNotFoundError(f"teacher {teacher!r} needs --{what} PATH (a local folder or file); {hint}")
    p = Path(path).expanduser()
    if not p.exists():
        raise FileNotFoundError(f"teacher {teacher!r}: --{what} {path} does not exist; {hint}")
    return p


def weight_files(path: str | os.PathLike) -> list[Path]:
    """The weight files of a folder (by suffix) or the file itself."""
    p = Path(path)
    if p.is_file():
        return [p]
    files = sorted(f for f in p.rglob("*") if f.is_file() and f.suffix in WEIGHT_SUFFIXES)
    if not files:
        raise FileNotFoundError(f"{p}: no weight files ({', '.join(WEIGHT_SUFFIXES)}) found in the folder")
    return files


def _cache_path() -> Path:
    root = os.environ.get("GEOSEM_CACHE") or os.path.join(os.path.expanduser("~"), ".cache", "geosem")
    return Path(root) / "weights_sha256.json"


def _load_cache(path: Path) -> dict:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}


def _save_cache(path: Path, cache: dict) -> None:
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(f".{os.getpid()}.tmp")
        tmp.write_text(json.dumps(cache, indent=1, sort_keys=True), encoding="utf-8")
        os.replace(tmp, path)
    except OSError:  # a read-only home only costs re-hashing next time
        pass


def file_sha256(path: Path, cache: dict) -> str:
    """SHA-256 of one file, taken from ``cache`` when path, mtime and size match."""
    st = path.stat()
    key = str(path.resolve())
    hit = cache.get(key)
    if hit and hit["mtime_ns"] == st.st_mtime_ns and hit["size"] == st.st_size:
        return hit["sha256"]
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 22), b""):
            h.update(block)
    cache[key] = {"mtime_ns": st.st_mtime_ns, "size": st.st_size, "sha256": h.hexdigest()}
    return cache[key]["sha256"]


def weights_sha256(path: str | os.PathLike) -> str:
    """One digest over every weight file under ``path`` (names relative to it included)."""
    p = Path(path)
    cache_file = _cache_path()
    cache = _load_cache(cache_file)
    files = weight_files(p)
    if len(files) == 1 and p.is_file():
        digest = file_sha256(files[0], cache)
    else:
        h = hashlib.sha256()
        for f in files:
            h.update(f"{f.relative_to(p).as_posix()}:{file_sha256(f, cache)}\n".encode())
        digest = h.hexdigest()
    _save_cache(cache_file, cache)
    return digest


def check_hf_config(folder: Path, teacher: str, model_types: tuple[str, ...], hint: str) -> dict:
    """Read ``folder/config.json`` and check its ``model_type``; clear errors otherwise."""
    if not folder.is_dir():
        raise FileNotFoundError(f"teacher {teacher!r}: --weights {folder} must be a folder saved with "
                                f"save_pretrained (config.json + model.safetensors); {hint}")
    cfg_path = folder / "config.json"
    if not cfg_path.is_file():
        raise FileNotFoundError(f"teacher {teacher!r}: {cfg_path} is missing; {hint}")
    try:
        cfg = json.loads(cfg_path.read_text(encoding="utf-8"))
    except ValueError as e:
        raise ValueError(f"teacher {teacher!r}: {cfg_path} is not valid JSON ({e})") from None
    got = cfg.get("model_type") if isinstance(cfg, dict) else None
    if got not in model_types:
        raise ValueError(f"teacher {teacher!r}: {cfg_path} has model_type {got!r}, expected one of "
                         f"{list(model_types)}; these are not {teacher} weights ({hint})")
    weight_files(folder)
    return cfg
