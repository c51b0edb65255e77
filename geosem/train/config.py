"""Training and evaluation configuration (typed defaults; YAML overrides them)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar


@dataclass
class TrainConfig:
    # valid values of the enumerated keys, checked when a config is loaded (geosem.config);
    # mixed_precision: bf16 runs the frozen-feature region in BF16 (losses / solver stay FP32);
    # fp16 is not offered (no loss scaling in the loop)
    CHOICES: ClassVar[dict[str, tuple[str, ...]]] = {
        "lr_schedule": ("constant", "cosine"), "mixed_precision": ("bf16", "no"),
        "protocol": ("shared", "denseflow")}
    global_batch: int = 24  # per-device batch x processes x accumulation
    per_device_batch: int = 0  # 0: global_batch split over the processes (no accumulation); > 0: a cap
    epochs: int = 25  # epochs (ignored when max_steps > 0)
    max_steps: int = 0  # optimizer steps; > 0 overrides epochs
    protocol: str = "shared"  # shared: Adam + lr_schedule (the paper's App. B.5) | denseflow: DenseFlow's
    # code: AdamW(lr, weight_decay, eps 1e-8), a linear OneCycle (onecycle_pct warm-up) per phase, and a new
    # optimiser and scheduler at model.denseflow.pose_start (epoch 25 of 40); docs/training.md
    lr: float = 1.0e-4  # Adam learning rate (protocol denseflow: AdamW's, the OneCycle peak)
    weight_decay: float = 0.0  # Adam weight decay (protocol denseflow: AdamW's decoupled decay)
    betas: list[float] = field(default_factory=lambda: [0.9, 0.999])  # Adam / AdamW betas
    onecycle_pct: float = 0.05  # protocol denseflow: warm-up share of each OneCycle (DenseFlow: 5%)
    onecycle_steps: int = 0  # protocol denseflow: steps each OneCycle is laid out over; 0 = its phase's
    # steps (the LR reaches 0 at the phase end); DenseFlow's code: 400100 (num_steps 40 x 10000 + 100)
    lr_schedule: str = "constant"  # constant | cosine (after warmup)
    warmup_steps: int = 0  # linear warm-up steps
    grad_clip: float = 0.0  # > 0: clip the global gradient norm
    log_every: int = 10  # steps between scalar logs
    image_every: int = 200  # steps between TensorBoard images (0 = never)
    ckpt_every: int = 500  # steps between checkpoints (a checkpoint is also written at the end)
    keep_last: int = 3  # checkpoints kept besides the best
    val_every: int = 0  # steps between validations; 0 = once per epoch; < 0 = never
    val_max_samples: int = 0  # > 0: validate on the first N validation samples only
    max_bad_steps: int = 20  # consecutive NaN/Inf steps before the run stops
    mixed_precision: str = "bf16"  # bf16 feature region | no
    val_images: int = 2  # validation samples drawn to TensorBoard (val/sample_<k>) at each validation
    progress: bool = True  # tqdm progress bars (training, validation) on the main process, on a TTY


@dataclass
class EvalConfig:
    CHOICES: ClassVar[dict[str, tuple[str, ...]]] = {
        "ransac_sampler": ("head_tail", "gumbel"), "ransac_minimal_sets": ("weighted", "uniform"),
        "ransac_refine": ("inliers", "p_weighted"),
    }
    ransac_rounds: int = 20  # RANSAC rounds
    ransac_matches: int = 8192  # matches drawn from P per round
    ransac_hypotheses: int = 100  # minimal sets of 3 per round
    ransac_threshold_m: float = 5.0  # soft inlier threshold
    ransac_refine_iters: int = 4  # refinement passes on hard inliers
    ransac_refine_threshold_m: float = 2.5  # hard inlier threshold for refinement
    ransac_sampler: str = "head_tail"  # head_tail | gumbel: two exact draws of the matches, same law
    ransac_minimal_sets: str = "weighted"  # weighted (FG^2: by P) | uniform (non-FG^2)
    ransac_refine: str = "inliers"  # inliers (FG^2: unit weights) | p_weighted (non-FG^2)
    batch_size: int = 8  # evaluation batch per process
    sample_forward: bool = False  # one sample per forward: rows bit-identical at any batch / process count
    max_samples: int = 0  # > 0: a fixed subset of N samples (seeded by eval.seed, the same for every run)
    seed: int = 0  # seed of the per-sample solver draws: (eval.seed, dataset index, mode)
