"""Predict the pose of every sample of a split, on one or many processes, exactly once each.

Each process runs the :class:`~geosem.train.batching.EvalSampler` shard (padded so every
process runs the same number of batches); the rows are gathered and de-duplicated by dataset
index, so the padding of the last shard is dropped. Failed solves keep their row with the
tile-centre / zero-yaw fallback and ``ok = 0``.

:func:`run_evaluation` (behind ``geosem eval``, the demo and the diagnostics) evaluates a
checkpoint on a split for both solver modes from one forward pass and writes the metrics, the
per-sample predictions and, with ``viz``, the figures.
"""

from __future__ import annotations

import csv
import inspect
import json
import logging
from dataclasses import dataclass, field
from pathlib import Path

import torch

from geosem.train.build import eval_draw_seeds


def to_device(batch: dict, device: torch.device) -> dict:
    """The batch on ``device``; its uint8 images converted to float32 in [0, 1] there
    (:func:`geosem.data.images.float_images`: the host builds and copies uint8 only)."""
    from geosem.data.images import float_images

    moved = {k: v.to(device, non_blocking=True) if torch.is_tensor(v) else v for k, v in batch.items()}
    return float_images(moved)


def call_predict_pose(model, pred: dict, batch: dict, ransac: bool, generator):
    fn = model.predict_pose
    if "generator" in inspect.signature(fn).parameters:
        return fn(pred, batch, ransac, generator=generator)
    return fn(pred, batch, ransac)


def _rows(pose, ok: torch.Tensor, batch: dict) -> list[dict]:
    ok = ok.detach().bool().cpu() & torch.isfinite(pose.t).all(-1).cpu()
    xy = torch.where(ok[:, None], pose.t.detach().float().cpu(), torch.zeros(2))
    yaw = torch.where(ok, pose.yaw_deg.detach().float().cpu(), torch.zeros(()))
    gt_xy, gt_yaw = batch["gt_xy_m"].float().cpu(), batch["gt_yaw_deg"].float().cpu()
    rows = []
    for i in range(len(ok)):
        rows.append({"_index": int(batch["_index"][i]), "sample_id": str(batch["sample_id"][i]),
                     "gt_east_m": float(gt_xy[i, 0]), "gt_north_m": float(gt_xy[i, 1]),
                     "gt_yaw_deg": float(gt_yaw[i]), "pred_east_m": float(xy[i, 0]),
                     "pred_north_m": float(xy[i, 1]), "pred_yaw_deg": float(yaw[i]), "ok": int(ok[i])})
    return rows


MODES = ("no_ransac", "ransac")  # solver modes: weighted Procrustes on sampled matches | RANSAC


def _progress(loader, enabled: bool, desc: str, total: int):
    """A tqdm bar over the batches (tqdm's ``disable=None``: none when stderr is not a TTY)."""
    if not enabled:
        return loader
    from tqdm.auto import tqdm

    return tqdm(loader, desc=desc, total=total, unit="batch", leave=False, dynamic_ncols=True, disable=None)


def sample_slices(batch: dict):
    """The one-sample batches of ``batch`` (tensors and lists sliced ``[i:i + 1]``)."""
    n = len(batch["_index"])
    for i in range(n):
        yield {k: v[i:i + 1] if torch.is_tensor(v) or isinstance(v, (list, tuple)) else v
               for k, v in batch.items()}


@torch.no_grad()
def map_split(model, loader, accelerator, per_batch, max_batches: int = 0, progress: bool = False,
              desc: str = "eval", sample_forward: bool = False) -> list[dict]:
    """One forward per batch; ``per_batch(pred, batch) -> rows`` (inside the FP32 region) on every
    process; the rows of all processes, de-duplicated on ``(row.get('_key'), row['_index'])`` and
    sorted by dataset index. The one evaluation loop: poses and diagnostics both go through it.
    ``progress``: a bar over the batches on the main process when stderr is a TTY.

    ``sample_forward`` (``eval.sample_forward``): the forward and ``per_batch`` run on each sample
    of the batch alone. The solver's draws are per sample in any case, but a batched forward's
    float rounding depends on the batch shape (GEMM / convolution kernels are chosen by shape);
    one sample at a time, a sample's row is bit-identical at any ``eval.batch_size`` and on any
    number of processes (docs/training.md, "Reproducibility contract"), at the cost of batching."""
    from accelerate.utils import gather_object

    from devices import fp32_region

    was_training = model.training
    model.eval()
    device = accelerator.device
    local: list[dict] = []
    batches = _progress(loader, progress and accelerator.is_main_process, desc,
                        min(len(loader), max_batches) if max_batches else len(loader))
    for b, batch in enumerate(batches):
        if max_batches and b >= max_batches:
            break
        batch = to_device(batch, device)
        for part in (sample_slices(batch) if sample_forward else (batch,)):
            pred = model(part)
            with fp32_region(pred, device=device) as pred:
                local += per_batch(pred, part)
    if batches is not loader:
        batches.close()
    model.train(was_training)
    rows = gather_object(local) if accelerator.num_processes > 1 else local
    unique = {(r.get("_key"), r["_index"]): r for r in rows}
    return [unique[k] for k in sorted(unique, key=lambda k: (str(k[0]), k[1]))]


def solver_generators(seed: int, batch: dict, mode: str, device) -> list[torch.Generator]:
    """One generator per sample of ``batch`` for solver ``mode``, seeded with ``(seed, dataset
    index, mode)`` (:func:`geosem.train.build.eval_draw_seeds`): a sample's pose is the same at
    any ``eval.batch_size``, on any number of processes, and whether the mode runs alone or next
    to the other (the same mechanism as the training loss's per-sample draws)."""
    from geosem.losses.reduce import sample_generators

    return sample_generators(eval_draw_seeds(seed, batch["_index"], mode), device)


def pose_rows(model, seed: int, modes: tuple[bool, ...], device):
    """``per_batch`` of :func:`map_split` solving the pose once per RANSAC mode (``_key`` = mode),
    with per-sample draws (:func:`solver_generators`)."""

    def per_batch(pred, batch) -> list[dict]:
        out = []
        for ransac in modes:
            generator = solver_generators(seed, batch, MODES[int(bool(ransac))], device)
            pose, ok = call_predict_pose(model, pred, batch, ransac, generator)
            out += [{**r, "_key": ransac} for r in _rows(pose, ok, batch)]
        return out

    return per_batch


@torch.no_grad()
def predict_split_modes(model, loader, accelerator, modes: tuple[bool, ...], seed: int,
                        max_batches: int = 0) -> dict[bool, list[dict]]:
    """Rows of every sample per RANSAC mode (``True`` = RANSAC), from one forward per batch."""
    rows = map_split(model, loader, accelerator, pose_rows(model, seed, modes, accelerator.device),
                     max_batches)
    out: dict[bool, list[dict]] = {m: [] for m in modes}
    for r in rows:
        out[r.pop("_key")].append(r)
    return out


def mode_rows(model, seed: int, modes: tuple[str, ...], device, on_batch=None):
    """``per_batch`` of :func:`map_split` for solver modes by name (:data:`MODES`; ``_key`` = mode),
    with per-sample draws like :func:`pose_rows`; ``on_batch(batch, pred, poses)`` (``poses``: mode
    -> ``(SE2, ok)``) sees every batch of this process (for figures)."""
    unknown = [m for m in modes if m not in MODES]
    if unknown or not modes:
        raise ValueError(f"solver modes {list(modes)}: expected a non-empty subset of {', '.join(MODES)}")

    def per_batch(pred, batch) -> list[dict]:
        poses, out = {}, []
        for mode in modes:
            generator = solver_generators(seed, batch, mode, device)
            poses[mode] = call_predict_pose(model, pred, batch, mode == "ransac", generator)
            out += [{**r, "_key": mode} for r in _rows(*poses[mode], batch)]
        if on_batch is not None:
            on_batch(batch, pred, poses)
        return out

    return per_batch


def predict_modes(model, loader, accelerator, modes: tuple[str, ...], seed: int, max_batches: int = 0,
                  progress: bool = False, on_batch=None, desc: str = "eval",
                  sample_forward: bool = False) -> dict[str, list[dict]]:
    """Rows of every sample per solver mode by name, from one forward per batch (:func:`mode_rows`;
    ``sample_forward``: see :func:`map_split`)."""
    per_batch = mode_rows(model, seed, modes, accelerator.device, on_batch)
    rows = map_split(model, loader, accelerator, per_batch, max_batches, progress, desc, sample_forward)
    out: dict[str, list[dict]] = {m: [] for m in modes}
    for r in rows:
        out[r.pop("_key")].append(r)
    return out


def predict_split(model, loader, accelerator, ransac: bool, seed: int, max_batches: int = 0) -> list[dict]:
    """Rows (see :data:`geosem.train.metrics.CSV_COLUMNS`) of every sample, on every process."""
    return predict_split_modes(model, loader, accelerator, (ransac,), seed, max_batches)[ransac]


# ---- a checkpoint on a split: the function behind `geosem eval` (and the demo, the diagnostics) ----

def resolve_checkpoint(path: str | Path) -> Path:
    """The checkpoint folder ``path`` names: a checkpoint (has ``model.safetensors``), a run
    directory or its ``checkpoints/`` folder (-> ``best/``, else the latest ``step_<N>``)."""
    from geosem.train.checkpoint import best_for_reading, list_checkpoints

    path = Path(path)
    if (path / "model.safetensors").is_file():
        return path
    root = path if path.name == "checkpoints" else path / "checkpoints"
    best = best_for_reading(root.parent, logging.getLogger("geosem.train")) if root.is_dir() else None
    if best is not None:  # verified against trainer.json's best step (re-copied after a kill)
        return best
    if (root / "best" / "model.safetensors").is_file():
        return root / "best"
    found = list_checkpoints(root)
    if found:
        return found[-1]
    if not path.exists():
        raise FileNotFoundError(f"--checkpoint {path}: no such folder")
    raise FileNotFoundError(f"--checkpoint {path}: neither a checkpoint folder (model.safetensors) nor a run "
                            f"directory with checkpoints/best or checkpoints/step_<N>")


def checkpoint_label(ckpt: Path) -> str:
    """``step_00000450`` or, for ``best/``, ``best-step_00000450`` (the step it was copied from)."""
    if ckpt.name != "best":
        return ckpt.name
    try:
        step = int(json.loads((ckpt / "trainer.json").read_text())["global_step"])
    except (OSError, ValueError, KeyError):
        return "best"
    return f"best-step_{step:08d}"


def run_dir_of(ckpt: Path) -> Path:
    """The run directory of ``<run>/checkpoints/<name>`` (the checkpoint's parent otherwise)."""
    return ckpt.parent.parent if ckpt.parent.name == "checkpoints" else ckpt.parent


def split_name(cfg, dataset, split: str) -> str:
    """The split as evaluated: KITTI's ``test`` is ``test1`` / ``test2`` (by ``data.area``);
    VIGOR / DReSS-D test splits carry their area (``test_cross``); others are ``split``."""
    real = str(getattr(dataset, "split", split))
    if cfg.data.dataset in ("vigor", "dressd") and real == "test":
        return f"test_{cfg.data.area}"
    return real


def default_eval_dir(ckpt: Path, name: str) -> Path:
    """``<run>/eval/<checkpoint label>_<split name>``: outside the rotating checkpoint folders."""
    return run_dir_of(ckpt) / "eval" / f"{checkpoint_label(ckpt)}_{name}"


def check_split(cfg, split: str) -> None:
    """A ValueError listing the dataset's split names when ``split`` is not one of them."""
    from geosem.data.build import SPLITS

    known = SPLITS.get(cfg.data.dataset, ("train", "val", "test"))
    if split not in known:
        raise ValueError(f"--split {split}: {cfg.data.dataset} has the splits {', '.join(known)}")


@dataclass
class EvalOutcome:
    """What :func:`run_evaluation` computed and wrote."""

    results: dict  # mode -> metrics
    out: Path
    split: str  # the split as evaluated (test1, test_cross, ...)
    checkpoint: Path
    figures: list[Path] = field(default_factory=list)


class VizCollector:
    """``on_batch`` hook keeping the first ``n`` samples of this process on the CPU for figures."""

    def __init__(self, n: int, cfg):
        self.n, self.cfg, self.samples = n, cfg, []

    def __call__(self, batch: dict, pred: dict, poses: dict) -> None:
        if len(self.samples) >= self.n:
            return
        heat = matching_heat(pred, batch, self.cfg)
        for i in range(len(batch["_index"])):
            if len(self.samples) >= self.n:
                return
            self.samples.append(sample_for_figure(batch, i, poses, None if heat is None else heat[i]))


def matching_heat(pred: dict, batch: dict, cfg) -> torch.Tensor | None:
    """``[B, n_s, n_s]`` matching mass of each satellite cell: ``MatchContext.P_pose`` (what the pose
    solvers sample from and weight with: ``P`` times the ground mass for GS-ViewBridge, ``P``
    otherwise) summed over the ground cells; None for a model without the FG^2 matching keys
    (DenseFlow: no dual-softmax matching)."""
    if any(k not in pred for k in ("desc_sat", "desc_grd", "dustbin")):
        return None
    from geosem.pose.predict import match_context

    ctx = match_context(pred, batch, cfg)
    return ctx.P_pose.sum(-1).reshape(-1, ctx.n_sat, ctx.n_sat).detach().float().cpu()


def sample_for_figure(batch: dict, i: int, poses: dict, heat) -> dict:
    """The ``sample`` dict of :func:`geosem.viz.sample_figure` for row ``i`` of a batch."""
    pred = {}
    for mode, (pose, ok) in poses.items():
        pred[mode] = (pose.t[i].detach().float().cpu().numpy(), float(pose.yaw_deg[i]), bool(ok[i]))
    return {"sample_id": str(batch["sample_id"][i]), "grd": batch["grd"][i].detach().float().cpu(),
            "sat": batch["sat"][i].detach().float().cpu(), "mpp": float(batch["sat_mpp"][i]),
            "gt_xy": batch["gt_xy_m"][i].detach().float().cpu().numpy(),
            "gt_yaw": float(batch["gt_yaw_deg"][i]), "pred": pred, "heat": heat}


def recall_thresholds(kitti: bool) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """``(metres, degrees)`` recall thresholds of the dataset's protocol (geosem.train.metrics)."""
    from geosem.train.metrics import KITTI_DEGREES, KITTI_METRES, VIGOR_JOINT

    if kitti:
        return KITTI_METRES, KITTI_DEGREES
    return tuple(m for m, _ in VIGOR_JOINT), tuple(d for _, d in VIGOR_JOINT)


def write_figures(out: Path, rows_by_mode: dict, samples: list[dict], kitti: bool) -> list[Path]:
    """``error_curves.png`` and ``samples/<k:05d>_<id>.png`` (as diagnose); returns the written paths."""
    import re

    from geosem import viz
    from geosem.train.metrics import pose_errors, rows_to_arrays

    errors = {}
    for mode, rows in rows_by_mode.items():
        a = rows_to_arrays(rows)
        errors[mode] = pose_errors(a["gt_xy"], a["gt_yaw"], a["pred_xy"], a["pred_yaw"])
    metres, degrees = recall_thresholds(kitti)
    written = [viz.save(viz.error_curves_figure(errors, metres, degrees), out / "error_curves.png")]
    for k, s in enumerate(samples):
        safe = re.sub(r"[^A-Za-z0-9._-]+", "_", s["sample_id"])[-60:]
        written.append(viz.save(viz.sample_figure(s), out / "samples" / f"{k:05d}_{safe}.png"))
    return written


def fixed_subset(dataset, n: int, seed: int):
    """``n > 0``: the same ``n`` samples of ``dataset`` for every run (a seeded draw without
    replacement, kept in dataset order), so that two runs' evaluations stay paired; else ``dataset``."""
    if n <= 0 or n >= len(dataset):
        return dataset
    import numpy as np

    keep = np.sort(np.random.default_rng(seed).permutation(len(dataset))[:n])
    return torch.utils.data.Subset(dataset, keep.tolist())


def run_evaluation(ckpt: str | Path, split: str = "test", modes: tuple[str, ...] = MODES,
                   out: str | Path | None = None, overrides: list[str] | None = None, viz: int = 0,
                   progress: bool = True, log=None) -> EvalOutcome:
    """Evaluate a checkpoint (or a run directory: its ``best/``) on ``split`` for each solver mode.

    One forward pass per batch feeds every mode. Writes into ``out`` (default
    :func:`default_eval_dir`): ``metrics.json``, ``metrics.md``, ``<mode>/predictions.csv`` and
    ``<mode>/metrics.json``; with ``viz > 0`` also ``error_curves.png`` and ``viz`` sample PNGs
    under ``samples/`` (linked from ``metrics.md``). ``run.device`` is binding.
    """
    from geosem.train import build
    from geosem.train.metrics import markdown_table, strict_json
    from geosem.train.serialize import atomic_dir

    log = log or logging.getLogger("geosem.train")
    ckpt = resolve_checkpoint(ckpt)
    check_split(load_eval_config(ckpt, overrides or []), split)
    cfg, acc, model = load_eval_model(ckpt, overrides, log)
    dataset = build.build_dataset(cfg, split)
    if len(dataset) == 0:
        raise ValueError(f"the {split} split of {cfg.data.root} has no samples: nothing to evaluate")
    name = split_name(cfg, dataset, split)
    dataset = fixed_subset(dataset, cfg.eval.max_samples, cfg.eval.seed)
    out = Path(out) if out else default_eval_dir(ckpt, name)
    loader = build.eval_loader(cfg, dataset, acc.num_processes, acc.process_index, cfg.eval.batch_size,
                               pin=build.pin_memory_for(acc.device))
    kitti = cfg.data.dataset == "kitti"
    collector = VizCollector(viz, cfg) if viz > 0 else None
    log.info("evaluating %s on %s (%d samples; %s) -> %s", ckpt, name, len(dataset), ", ".join(modes), out)
    rows_by_mode = predict_modes(model, loader, acc, modes, cfg.eval.seed, progress=progress,
                                 on_batch=collector, desc=f"eval {name}",
                                 sample_forward=cfg.eval.sample_forward)
    results: dict[str, dict] = {}
    for mode, rows in rows_by_mode.items():
        if len(rows) != len(dataset):
            raise RuntimeError(f"evaluation produced {len(rows)} rows for {len(dataset)} samples")
        results[mode] = evaluate_rows(rows, kitti)
    figures: list[Path] = []
    if acc.is_main_process:  # into a temporary folder renamed into place: never half written
        with atomic_dir(out) as dest:
            for mode, rows in rows_by_mode.items():
                write_predictions(dest / mode / "predictions.csv", rows)
                (dest / mode / "metrics.json").write_text(strict_json(results[mode]))
            if collector is not None:
                figures = write_figures(dest, rows_by_mode, collector.samples, kitti)
            from devices.fingerprint import machine_fingerprint

            meta = {"checkpoint": str(ckpt), "split": name, "split_arg": split, "dataset": cfg.data.dataset,
                    "device": str(acc.device), "batch_size": int(cfg.eval.batch_size),
                    "processes": int(acc.num_processes), "sample_forward": bool(cfg.eval.sample_forward),
                    "fingerprint": machine_fingerprint(str(acc.device))}
            md = markdown_table({f"{checkpoint_label(ckpt)} {name} ({m})": v for m, v in results.items()})
            (dest / "metrics.md").write_text(md + figure_links(dest, figures))
            (dest / "metrics.json").write_text(strict_json({**results, "meta": meta}))  # last
        figures = [out / p.relative_to(dest) for p in figures]
    acc.wait_for_everyone()
    return EvalOutcome(results, out, name, ckpt, figures)


def figure_links(out: Path, figures: list[Path]) -> str:
    """Markdown links (relative to ``out``) to the written figures."""
    if not figures:
        return ""
    lines = ["", "## Figures", ""]
    for p in figures:
        rel = p.relative_to(out).as_posix()
        lines.append(f"- [{rel}]({rel})" if p.name != "error_curves.png" else
                     f"![cumulative error curves]({rel})")
    return "\n".join(lines) + "\n"


def evaluate_checkpoint(ckpt: str | Path, split: str, modes: tuple[str, ...], out: str | Path | None = None,
                        overrides: list[str] | None = None, viz: int = 0, progress: bool = True) -> dict:
    """Metrics per mode (see :func:`run_evaluation`, which also says where they were written)."""
    return run_evaluation(ckpt, split, modes, out, overrides, viz, progress).results


def write_predictions(path: Path, rows: list[dict]) -> None:
    from geosem.train.metrics import CSV_COLUMNS, round_row

    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=CSV_COLUMNS, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow(round_row(r))


def read_predictions(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return [{**r, "ok": int(r["ok"])} for r in csv.DictReader(f)]


def evaluate_rows(rows: list[dict], kitti: bool) -> dict:
    from geosem.train.metrics import metrics_from_rows, round_row

    return metrics_from_rows([round_row(r) for r in rows], kitti=kitti)


def load_eval_config(ckpt: Path, overrides: list[str]):
    from geosem.config import load_config

    cfg_path = ckpt / "config.yaml"
    if not cfg_path.is_file():
        raise FileNotFoundError(f"{ckpt}: no config.yaml; pass a checkpoint folder written by geosem train")
    return load_config(cfg_path, overrides)


def checkpoint_build_config(cfg):
    """The config a checkpoint's model is built from before its weights are loaded: DenseFlow
    checkpoints hold every tensor, so its initialisation files (``model.denseflow.weights_path`` /
    ``raft_path``, which ``init: imagenet`` requires) need not be at hand to evaluate one."""
    if str(cfg.model.backend) != "denseflow":
        return cfg
    from omegaconf import OmegaConf

    out = OmegaConf.create(OmegaConf.to_container(cfg, resolve=True))
    df = out.model.denseflow
    df.init, df.weights_path, df.raft_path = "random", "", ""
    return out


def load_eval_model(ckpt: str | Path, overrides: list[str] | None = None, log=None):
    """``(cfg, accelerator, model)``: the checkpoint's config (plus overrides) and its weights on the
    bound ``run.device`` (:func:`geosem.train.build.bind_run_device`), ready for :func:`map_split`.
    ``ckpt`` may be a run directory (:func:`resolve_checkpoint`)."""
    from geosem.train import build
    from geosem.train.checkpoint import load_model_weights, read_tensors, verify_checksums

    ckpt = resolve_checkpoint(ckpt)
    cfg = load_eval_config(ckpt, overrides or [])
    dev = build.bind_run_device(cfg, log)
    acc = build.make_accelerator(dev, mixed_precision="no")
    model = build.build_model(checkpoint_build_config(cfg))
    weights = ckpt / "model.safetensors"
    tensors = read_tensors(weights)
    verify_checksums(ckpt)  # a flipped byte is a damaged checkpoint, not a silent evaluation
    load_model_weights(model, tensors, str(weights))
    model.to(acc.device)
    return cfg, acc, model
