"""Dataset registry and factory used by the training harness.

``build_dataset(cfg.data, split, model_cfg=None, need_targets=None)`` returns a torch Dataset
of sample dicts (docs/contracts.md); :func:`make_loader` wraps it in a DataLoader with
:func:`geosem.data.sample.collate` and :func:`geosem.data.io.worker_init`.
"""

from __future__ import annotations

from pathlib import Path

from geosem.data.sample import TARGET_KINDS, collate

DATASETS = {  # name -> (module, class)
    "vigor": ("geosem.data.vigor", "VigorDataset"),
    "dressd": ("geosem.data.dressd", "DressDDataset"),
    "kitti": ("geosem.data.kitti", "KittiDataset"),
}
SPLITS = {"vigor": ("train", "val", "test"), "dressd": ("train", "val", "test"),
          "kitti": ("train", "val", "test", "test1", "test2")}


def split_label(data_cfg, split: str) -> str:
    """The split as evaluated, the one name of folders, logs and metrics (docs/training.md,
    "Output names"): ``test`` is ``test_<data.area>`` for VIGOR / DReSS-D and ``test1`` /
    ``test2`` (same / cross area) for KITTI; any other split keeps its name."""
    if split != "test":
        return split
    if data_cfg.dataset in ("vigor", "dressd"):
        return f"test_{data_cfg.area}"
    if data_cfg.dataset == "kitti":
        return "test2" if data_cfg.area == "cross" else "test1"
    return split


def dataset_class(name: str):
    if name not in DATASETS:
        raise ValueError(f"unknown dataset '{name}' (data.dataset); known: {', '.join(DATASETS)}")
    import importlib

    mod, cls = DATASETS[name]
    return getattr(importlib.import_module(mod), cls)


def targets_from_model(model_cfg) -> set[str]:
    """Target kinds a model config needs: every kind, unless the config says otherwise through
    an optional ``need_targets`` list (the loss owner decides which terms are on)."""
    if model_cfg is None:
        return set()
    need = getattr(model_cfg, "need_targets", None)
    return set(need) if need is not None else set()


def build_dataset(data_cfg, split: str, model_cfg=None, need_targets=None):
    """The dataset ``data_cfg.dataset`` for ``split``; ``need_targets`` (a set of
    ``grd_depth``, ``grd_sem``, ``sat_height``, ``sat_sem``) overrides what ``model_cfg`` asks."""
    cls = dataset_class(data_cfg.dataset)
    if split not in SPLITS[data_cfg.dataset]:
        known = ", ".join(SPLITS[data_cfg.dataset])
        raise ValueError(f"unknown split '{split}' for {data_cfg.dataset}; known: {known}")
    from geosem.data.synth.generate import incomplete_reason

    unfinished = incomplete_reason(data_cfg.root)
    if unfinished:  # never read the remains of an interrupted generation as a data set
        from geosem.data.io import DataError

        raise DataError(f"{unfinished}; regenerate it (geosem synth --preset <preset> --out "
                        f"{Path(data_cfg.root).parent} --force, or geosem train with data.synth_preset set)")
    need = set(need_targets) if need_targets is not None else targets_from_model(model_cfg)
    unknown = need - set(TARGET_KINDS)
    if unknown:
        raise ValueError(f"unknown target kinds {sorted(unknown)}; known: {', '.join(TARGET_KINDS)}")
    return cls(data_cfg, split, need)


def make_loader(dataset, batch_size: int, shuffle: bool, num_workers: int = 0, drop_last: bool = False,
                sampler=None, **kwargs):
    """A DataLoader with the project collate, one OpenCV/torch thread per worker and the loading
    processes' malloc settings (:func:`geosem.data.io.tune_malloc`)."""
    import torch

    from geosem.data.io import before_fork, tune_malloc, worker_init

    before_fork(num_workers)
    if not num_workers:  # this process loads; a worker takes the settings in worker_init
        tune_malloc()
    return torch.utils.data.DataLoader(
        dataset, batch_size=batch_size, shuffle=shuffle and sampler is None, sampler=sampler,
        num_workers=num_workers, collate_fn=collate, worker_init_fn=worker_init if num_workers else None,
        drop_last=drop_last, persistent_workers=num_workers > 0, pin_memory=False, **kwargs,
    )
