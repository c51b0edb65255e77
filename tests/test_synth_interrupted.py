"""An interrupted synthetic generation is never reused as if complete (issue 27, item 3).

The generator writes into ``<out>/.synth.tmp-<host>-<pid>``, certifies each data-set folder in
its marker file, renames it into place and writes ``synth_info.json`` last. The old generator
wrote in place: killed 1.3 s in, a rerun trained on 33 of 66 label lines and exited 0."""

from __future__ import annotations

import hashlib
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from fault_helpers import ENV, ROOT

from geosem.data.io import DataError
from geosem.data.synth.generate import INFO, MARKER, incomplete_reason

SKIP = {MARKER, "resized", "targets_teacher_like"}


def _digest(p: Path) -> str:
    """SHA-256 of a file; of a safetensors file's tensors and sorted metadata (its header's key
    order varies from one writer process to the next)."""
    if p.suffix != ".safetensors":
        return hashlib.sha256(p.read_bytes()).hexdigest()
    from safetensors import safe_open

    h = hashlib.sha256()
    with safe_open(str(p), framework="np") as f:
        h.update(repr(sorted((f.metadata() or {}).items())).encode())
        for k in sorted(f.keys()):  # noqa: SIM118
            h.update(k.encode() + f.get_tensor(k).tobytes())
    return h.hexdigest()


def _tree(root: Path) -> dict[str, str]:
    return {p.relative_to(root).as_posix(): _digest(p)
            for p in sorted(root.rglob("*")) if p.is_file() and not SKIP & set(p.relative_to(root).parts)}


@pytest.fixture(scope="module")
def fresh(tmp_path_factory) -> Path:
    """A complete generation by the current code (seed 0), the reference of every case."""
    from geosem.data.synth.generate import generate

    out = tmp_path_factory.mktemp("fresh")
    generate("tiny", out, seed=0, progress=False)
    return out


@pytest.fixture(scope="module")
def reference(fresh):
    return {name: _tree(fresh / name) for name in ("VIGOR", "KITTI")}


def _copy(fresh: Path, dest: Path) -> Path:
    dest.mkdir(parents=True)
    shutil.copy2(fresh / INFO, dest / INFO)
    return shutil.copytree(fresh / "VIGOR", dest / "VIGOR")


def _ensure(out: Path, name: str = "VIGOR"):
    from geosem.config import load_config
    from geosem.train.cli_train import ensure_synthetic

    cfg = load_config("tiny", [f"data.root={out / name}", "data.synth_preset=tiny"])
    ensure_synthetic(cfg)


@pytest.mark.slow
@pytest.mark.parametrize("delay", [0.5, 3.0])
def test_a_generation_killed_at_any_moment_is_regenerated_whole(tmp_path, reference, delay):
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "geosem", "synth", "--preset", "tiny", "--out", str(out)],
                            cwd=ROOT, env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    time.sleep(delay)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    from geosem.data.synth.generate import generate

    for name in ("VIGOR", "KITTI"):  # under its final name a folder is complete or absent
        assert not (out / name).exists() or _tree(out / name) == reference[name]
    # the rerun (geosem synth; geosem train generates only under ./data_cache/, issue 26)
    assert not generate("tiny", out, seed=0, progress=False)["skipped"]
    assert (out / INFO).is_file() and _tree(out / "VIGOR") == reference["VIGOR"]
    assert not list(out.glob(".synth.tmp-*"))  # the killed run's temporary folder is gone


def test_leftovers_of_dead_local_writers_go_and_other_hosts_stay(tmp_path):
    """A temporary folder of a killed generation of this host is removed; one of another host (on
    a shared file system it may still be writing) and one of a living process are kept."""
    import socket

    from geosem.data.synth.generate import _remove_leftovers

    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    host = socket.gethostname()
    names = {"dead": f".synth.tmp-{host}-{dead.pid}", "alive": f".synth.tmp-{host}-{os.getpid()}",
             "other": ".synth.tmp-another-node-12345"}
    for n in names.values():
        (tmp_path / n).mkdir()
    _remove_leftovers(tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([names["alive"], names["other"]])


def test_a_failure_between_the_renames_leaves_no_partial_folder(tmp_path, reference, monkeypatch):
    import geosem.train.serialize as ser
    from geosem.data.synth.generate import generate

    real, calls = ser.replace_dir, []

    def fail_second(*a):
        calls.append(a)
        if len(calls) == 2:
            raise OSError("injected failure between the two data sets' renames")
        real(*a)

    monkeypatch.setattr(ser, "replace_dir", fail_second)
    with pytest.raises(OSError, match="injected failure"):
        generate("tiny", tmp_path, seed=0, progress=False)
    monkeypatch.setattr(ser, "replace_dir", real)
    assert not (tmp_path / INFO).exists() and not (tmp_path / "KITTI").exists()
    assert incomplete_reason(tmp_path / "VIGOR") is None  # renamed whole, certified
    assert _tree(tmp_path / "VIGOR") == reference["VIGOR"]


def _legacy_partial(fresh: Path, tmp_path: Path) -> Path:
    """The remains of the generator before this fix, killed mid-way: written in place, half the
    label lines, a plain-text marker, no synth_info.json."""
    root = _copy(fresh, tmp_path / "out")
    (root.parent / INFO).unlink()
    (root / MARKER).write_text("written by geosem synth; regenerating deletes this folder\n")
    for labels in root.glob("splits__corrected/*/*.txt"):
        lines = labels.read_text().splitlines()
        labels.write_text("\n".join(lines[: len(lines) // 2]) + "\n")
    return root


def test_a_legacy_partial_root_is_refused_naming_why(fresh, tmp_path):
    from omegaconf import OmegaConf

    from geosem.data.build import build_dataset
    from geosem.data.config import DataConfig

    root = _legacy_partial(fresh, tmp_path)
    cfg = OmegaConf.merge(OmegaConf.structured(DataConfig), {"dataset": "vigor", "root": str(root)})
    with pytest.raises(DataError, match="incomplete synthetic generation .*the generation was interrupted"):
        build_dataset(cfg, "train")


def test_a_legacy_partial_root_is_regenerated_where_generation_is_asked(fresh, tmp_path, reference):
    root = _legacy_partial(fresh, tmp_path)
    _ensure(root.parent)
    assert _tree(root) == reference["VIGOR"]


def test_a_copied_finished_folder_stays_valid(fresh, tmp_path):
    root = _copy(fresh, tmp_path / "a")
    alone = shutil.copytree(root, tmp_path / "b" / "VIGOR")  # without the parent's synth_info.json
    assert incomplete_reason(alone) is None
