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


def _fresh_root(root: Path) -> None:
    """Empty a data-set folder this generator made before (marker file); refuse foreign ones."""
    marker = root / MARKER
    if root.exists() and any(root.iterdir()):
        if not marker.is_file():
            raise SynthOutputError(
                f"{root} exists and was not written by `geosem synth`; choose another --out"
            )
        shutil.rmtree(root)
    root.mkdir(parents=True, exist_ok=True)
    marker.write_text("written by geosem synth; regenerating deletes this folder\n", encoding="utf-8")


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
    data sets it is left alone (``force`` regenerates). ``synth_info.json`` is written last, so
    an interrupted run is redone. Returns the info dict.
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
    out.mkdir(parents=True, exist_ok=True)
    (out / INFO).unlink(missing_ok=True)
    for name in sets:
        _fresh_root(out / ROOTS[name])
    total = sum(mod.n_items(p) for key, mod in (("vigor", vigor), ("kitti", kitti), ("dressd", dressd))
                if key in sets)
    t0 = time.time()
    info = {"preset": preset, "seed": int(seed), "version": SYNTH_VERSION, "datasets": list(sets)}
    with tqdm(total=total, desc=f"synth {preset}", unit="img", disable=None if progress else True) as bar:
        if "vigor" in sets:
            info["vigor"] = vigor.write_vigor(out, p, seed, bar)
        if "kitti" in sets:
            info["kitti"] = kitti.write_kitti(out, p, seed, bar)
        if "dressd" in sets:
            info["dressd"] = dressd.write_dressd(out, p, seed, bar)
    info["seconds"] = round(time.time() - t0, 2)
    (out / INFO).write_text(json.dumps(info, indent=2, sort_keys=True) + "\n", encoding="utf-8")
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
