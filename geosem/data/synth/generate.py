"""Top level of the synthetic generator: ``generate(preset, out, seed)``."""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

from geosem.data.synth.presets import SYNTH_VERSION, get_preset

INFO = "synth_info.json"
MARKER = ".geosem_synth"
ROOTS = {"vigor": "VIGOR", "kitti": "KITTI", "dressd": "DReSS-D"}
DATASETS = ("vigor", "kitti", "dressd")
DEFAULT_DATASETS = ("vigor", "kitti")  # what `generate` writes when not told (dressd on request)


def _parse_datasets(datasets) -> tuple[str, ...]:
    if isinstance(datasets, str):
        datasets = [d.strip() for d in datasets.split(",") if d.strip()]
    bad = [d for d in datasets if d not in DATASETS]
    if bad or not datasets:
        raise ValueError(f"unknown datasets {bad or datasets!r}; choose from {', '.join(DATASETS)}")
    return tuple(d for d in DATASETS if d in datasets)


class SynthOutputError(ValueError):
    """The output folder cannot be written (it holds data this generator did not make)."""


def _check_ours(root: Path) -> None:
    """Refuse to replace a non-empty data-set folder this generator did not make (no marker)."""
    if root.exists() and any(root.iterdir()) and not (root / MARKER).is_file():
        raise SynthOutputError(f"{root} exists and was not written by `geosem synth`; choose another --out")


def _fresh_root(root: Path) -> None:
    """An empty data-set folder with the generator's marker file."""
    root.mkdir(parents=True, exist_ok=True)
    note = "written by geosem synth; regenerating deletes this folder\n"
    (root / MARKER).write_text(note, encoding="utf-8")


def _remove_leftovers(out: Path) -> None:
    """Temporary folders of generations into ``out`` whose process is gone (killed on this host;
    :func:`geosem.train.serialize.writer_gone`). Another host's folder is left alone: on a
    shared file system its generation may still be running."""
    import socket

    from geosem.train.serialize import writer_gone

    host = socket.gethostname()
    for p in out.glob(".synth.tmp-*"):
        if writer_gone(p.name[len(".synth.tmp-"):], host):
            shutil.rmtree(p, ignore_errors=True)


def _certified(root: Path) -> dict | None:
    """The completion record of the marker file (None: an older or unfinished folder)."""
    try:
        rec = json.loads((root / MARKER).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return rec if isinstance(rec, dict) and rec.get("complete") is True else None


def incomplete_reason(root: str | Path) -> str | None:
    """Why the data-set folder ``root`` (``<out>/VIGOR`` or ``<out>/KITTI``) is not a finished
    generation (None: finished, or not made by this generator).

    A folder with the generator's marker is finished when the marker certifies it (written into
    the folder just before it is renamed into place: a copy of the folder stays valid) or when
    ``<out>/synth_info.json`` (written last) lists its data set; anything else is the remains of
    an interrupted generation (the generator before this check wrote in place)."""
    root = Path(root)
    if not (root / MARKER).is_file():
        return None
    if _certified(root):
        return None
    info = existing_info(root.parent)
    name = next((k for k, v in ROOTS.items() if v == root.name), None)
    if info is None:
        return f"{root} is an incomplete synthetic generation (no {root.parent / INFO}, written last: " \
               f"the generation was interrupted)"
    if name is not None and name not in info.get("datasets", []):
        return f"{root} is not part of the finished generation in {root.parent / INFO} (its data sets: " \
               f"{', '.join(info.get('datasets', []))}): the generation that made it was interrupted"
    return None


def existing_info(out: str | Path) -> dict | None:
    """The ``synth_info.json`` of a finished generation in ``out`` (None if absent or unreadable)."""
    p = Path(out) / INFO
    try:
        return json.loads(p.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError):
        return None


def is_generated(out: str | Path, preset: str, seed: int = 0, datasets=DEFAULT_DATASETS) -> bool:
    info = existing_info(out)
    want = {
        "preset": preset,
        "seed": int(seed),
        "version": SYNTH_VERSION,
        "datasets": list(_parse_datasets(datasets)),
    }
    return info is not None and all(info.get(k) == v for k, v in want.items())


def generate(
    preset: str, out: str | Path, seed: int = 0, datasets=DEFAULT_DATASETS, force: bool = False,
    progress: bool = True
) -> dict:
    """Write the synthetic data sets of ``preset`` under ``out`` (``VIGOR/``, ``KITTI/``; ``DReSS-D/``
    when ``datasets`` names ``dressd``).

    Deterministic from ``seed``. When ``out`` already holds this preset, seed, version and
    data sets it is left alone (``force`` regenerates). Everything is written into a temporary
    folder ``<out>/.synth.tmp-<host>-<pid>`` and renamed into place; ``synth_info.json``, the
    completion mark, is removed first and written last, so a kill at any moment leaves either
    the previous complete set or folders without the mark, which are regenerated
    (:func:`incomplete_reason`) and never read as complete. Returns the info dict.
    """
    from tqdm import tqdm

    from geosem.data.synth import dressd, kitti, vigor

    p = get_preset(preset)
    sets = _parse_datasets(datasets)
    out = Path(out)
    if not force and is_generated(out, preset, seed, sets):
        info = existing_info(out)
        info["skipped"] = True
        return info
    import os
    import socket

    from geosem.train.serialize import fsync_dir, replace_dir

    out.mkdir(parents=True, exist_ok=True)
    for name in sets:
        _check_ours(out / ROOTS[name])
    _remove_leftovers(out)
    tag = f"{socket.gethostname()}-{os.getpid()}"
    tmp = out / f".synth.tmp-{tag}"  # everything is written here, then renamed into place
    shutil.rmtree(tmp, ignore_errors=True)
    for name in sets:
        _fresh_root(tmp / ROOTS[name])
    total = sum(mod.n_items(p) for key, mod in (("vigor", vigor), ("kitti", kitti), ("dressd", dressd))
                if key in sets)
    t0 = time.time()
    info = {"preset": preset, "seed": int(seed), "version": SYNTH_VERSION, "datasets": list(sets)}
    with tqdm(total=total, desc=f"synth {preset}", unit="img", disable=None if progress else True) as bar:
        if "vigor" in sets:
            info["vigor"] = vigor.write_vigor(tmp, p, seed, bar)
        if "kitti" in sets:
            info["kitti"] = kitti.write_kitti(tmp, p, seed, bar)
        if "dressd" in sets:
            info["dressd"] = dressd.write_dressd(tmp, p, seed, bar)
    info["seconds"] = round(time.time() - t0, 2)
    for name in sets:  # certify each folder before it goes into place
        rec = {"complete": True, "preset": preset, "seed": int(seed), "version": SYNTH_VERSION,
               "dataset": name, "note": "written by geosem synth; regenerating deletes this folder"}
        (tmp / ROOTS[name] / MARKER).write_text(json.dumps(rec, indent=1) + "\n", encoding="utf-8")
    (out / INFO).unlink(missing_ok=True)  # the completion mark goes before the folders change ...
    fsync_dir(out)
    for name in sets:
        replace_dir(tmp / ROOTS[name], out / ROOTS[name], tag)
    shutil.rmtree(tmp, ignore_errors=True)
    fsync_dir(out)
    info_tmp = out / f".{INFO}.tmp-{tag}"  # ... and comes back last, itself atomically
    info_tmp.write_text(json.dumps(info, indent=2, sort_keys=True) + "\n", encoding="utf-8")
    os.replace(info_tmp, out / INFO)
    fsync_dir(out)
    info["skipped"] = False
    return info


def summary(info: dict) -> str:
    """A few human-readable lines about a generation."""
    lines = [
        f"preset {info['preset']} seed {info['seed']} (v{info['version']})"
        + (" already present, skipped" if info.get("skipped") else f" in {info.get('seconds', 0):.1f} s")
    ]
    for name, c in info.get("vigor", {}).get("cities", {}).items():
        lines.append(
            f"  VIGOR {name}: {c['panoramas']} panoramas, {c['tiles']} tiles, {c['sat_mpp']:.4f} m/px"
        )
    for name, c in info.get("dressd", {}).get("cities", {}).items():
        lines.append(f"  DReSS-D {name}: {c['panoramas']} panoramas, {c['tiles']} tiles, "
                     f"{c['sat_mpp']:.4f} m/px ({c['tile_m']:.1f} m)")
    if "kitti" in info:
        k = info["kitti"]
        lines.append(
            "  KITTI: "
            + ", ".join(f"{n} {name.split('_')[0]}" for name, n in sorted(k["frames"].items()))
            + f" frames, image {k['image_hw']}, satmap {k['sat_px']} px"
            f" at {k['sat_mpp']:.5f} m/px"
        )
    return "\n".join(lines)
