"""Data configuration (typed defaults; YAML overrides them)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar


@dataclass
class TeacherLikeConfig:
    """``data.synthetic_targets: teacher_like``: how the exact synthetic targets are degraded into
    what the frozen teachers would give (geosem/data/synth/teacher_like.py, docs/synthetic.md).
    Sizes are fractions of the image width, so they mean the same at every resolution."""

    seed: int = 0  # seeds every draw, together with each image's path
    # ground depth: DA^2 SphereViT relative radial depth, made metric by the 2.5 m scale rule
    depth_edge_blur: float = 0.006  # Gaussian sigma of the log-depth blur (x width; 1.5 px at 256): the
    # teacher's smooth output mixes near and far surfaces across occlusion edges
    depth_mul_sigma: float = 0.10  # std of the smooth log-multiplicative error: the teacher's relative
    # depth drifts by ~10 % over the view (scale-invariant training; relative-depth AbsRel ~0.1)
    depth_mul_scale: float = 0.15  # correlation length of that error (x width)
    depth_max_m: float = 100.0  # farther metric depth is invalid (the teacher CLI's --max-depth)
    # satellite height: Depth Anything V2 on the tile, min-max normalised per tile
    height_noise_sigma: float = 0.05  # std of the smooth additive error (units of the tile's height span):
    # a monocular relative height is not linear in metres and drifts over the tile
    height_noise_scale: float = 0.2  # correlation length of that error (x width)
    height_blur: float = 0.01  # Gaussian sigma (x width; 1.3 px at 128): roof edges become ramps
    # semantics: SAM3 text-prompted masks (paved, building, vegetation)
    mask_boundary_px: int = 2  # each class's boundary eroded or dilated (random) by 0..this many pixels
    mask_miss_area: float = 0.002  # components smaller than this share of the image are small objects...
    mask_miss_prob: float = 0.5  # ...and are missed with this probability (poles, small trees, far cars)
    mask_confusion_prob: float = 0.05  # share of components given another class (prompt confusion)
    mask_score_min: float = 0.6  # per-component confidence ~ U(mask_score_min, 1) (SAM3 mask scores)


@dataclass
class DataConfig:
    # valid values of the enumerated keys, checked when a config is loaded (geosem.config)
    CHOICES: ClassVar[dict[str, tuple[str, ...]]] = {
        "dataset": ("vigor", "kitti", "dressd", "toy"), "area": ("same", "cross"),
        "orientation": ("unknown", "known"), "label_root": ("splits", "splits_new", "splits__corrected"),
        "kitti_tile": ("north_up", "heading_up"), "synthetic_targets": ("exact", "teacher_like"),
        "resized_cache": ("off", "targets", "all")}
    dataset: str = "vigor"  # vigor | kitti | dressd (the synthetic set is written in these layouts)
    root: str = "data_cache/synth_demo/VIGOR"  # dataset root folder
    synth_preset: str = ""  # when set, `geosem train` generates this synthetic preset at root if absent
    synth_seed: int = 0  # seed of that generated world (not run.seed: all seeds of a study share one world)
    label_root: str = "splits__corrected"  # VIGOR label folder: splits | splits_new | splits__corrected
    area: str = "same"  # same | cross (VIGOR / DReSS-D)
    cities: list[str] = field(default_factory=list)  # same-area cities; empty = every city found
    train_cities: list[str] = field(default_factory=list)  # cross-area training cities
    test_cities: list[str] = field(default_factory=list)  # cross-area test cities
    positives_only: bool = True  # VIGOR: positives only, or also the three semi-positives
    orientation: str = "unknown"  # unknown (random yaw roll) | known
    val_fraction: float = 0.2  # seeded validation share of the training list
    val_seed: int = 0  # seed of the train/validation split
    grd_size: list[int] = field(default_factory=lambda: [320, 640])  # ground image [H, W] fed to the model
    sat_size: list[int] = field(default_factory=lambda: [512, 512])  # satellite image [H, W]
    mpp_override: float = 0.0  # > 0: metres per pixel at native tile size for every city (DReSS-D)
    city_mpp: dict[str, float] = field(default_factory=dict)  # extra/overriding per-city m/px at 640 px
    tile_zoom: int = 20  # Web-Mercator zoom of tiles of cities without an m/px entry (DReSS: 18)
    tile_ref_px: int = 640  # VIGOR layout: the tile size (px) at which one pixel is one zoom-`tile_zoom`
    # Web-Mercator pixel and in which the label offsets and city_mpp are given (VIGOR: 640 at zoom 20;
    # DReSS: 224 at zoom 18, its code's "origin size"); 0 = each tile's native size
    shift_range_m: float = 20.0  # KITTI: training / test shift noise range (+-)
    rot_range_deg: float = 10.0  # KITTI: orientation noise range (+-); 180 = unknown orientation
    kitti_tile: str = "north_up"  # KITTI tile: north_up (noise = prior_yaw_deg) | heading_up (tile rotated)
    split_dir: str = ""  # KITTI folder with {train,test1,test2}_files.txt; empty = <root>
    eval_seed: int = 0  # seeds the fixed per-sample rolls / noise of val and test samples
    targets_dir: str = ""  # pseudo-target cache folder; empty = <root>/targets (synthetic_targets: exact)
    # or <root>/targets_teacher_like (synthetic_targets: teacher_like)
    synthetic_targets: str = "exact"  # synthetic sets: exact (the generator's geometry) | teacher_like
    # (derived once, seeded, imitating DA^2 / Depth Anything V2 / SAM3; see data.teacher_like)
    teacher_like: TeacherLikeConfig = field(default_factory=TeacherLikeConfig)
    allow_foreign_targets: bool = False  # accept targets made by another producer configuration
    resized_cache: str = "off"  # off | targets | all (images too): stored resized to the input size
    resized_dir: str = ""  # resized-cache folder; empty = <targets_dir>/resized (docs/data.md)
    skip_bad_samples: bool = False  # count and report unreadable samples instead of failing
    num_workers: int = 2  # DataLoader workers per process
