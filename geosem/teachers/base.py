"""The teacher interface, the per-image metadata and the registry of teachers.

A teacher maps one decoded image to one or more target kinds of the cache
(``geosem.data.targets.TARGET_KINDS``)::

    outputs = teacher.predict(image_rgb_uint8, meta)   # {kind: {tensor name: np.ndarray}}

Outputs are at the teacher's working resolution; the runner resizes them to the store size
and writes them with ``write_target`` under ``teacher.provenance()``.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

VIEWS = ("grd", "sat")
CAMERAS = ("equirect", "pinhole", "satellite")


@dataclass(frozen=True)
class ImageMeta:
    """What a teacher may need to know about one image besides its pixels."""

    relpath: str  # path relative to the dataset root (names the target file)
    view: str  # grd | sat
    camera: str  # equirect | pinhole | satellite
    cam_height_m: float = 0.0  # ground camera height above the road (2.5 VIGOR, 1.65 KITTI)
    K: np.ndarray | None = None  # pinhole intrinsics [3, 3] at the native image size
    extra: dict = field(default_factory=dict)


@runtime_checkable
class Teacher(Protocol):
    """A frozen model producing pseudo-targets."""

    name: str  # registry name, e.g. "da2"
    kinds: tuple[str, ...]  # target kinds predict() may return

    def provenance(self) -> Any:  # geosem.data.targets.Provenance
        """The configuration identity recorded in every file it writes."""
        ...

    def predict(self, image_rgb_uint8: np.ndarray, meta: ImageMeta) -> dict[str, dict[str, np.ndarray]]:
        """``uint8 [H, W, 3]`` RGB -> ``{kind: {tensor name: array}}``."""
        ...


# registry name -> (module, factory, what it produces); factories take (options: TeacherOptions)
TEACHERS: dict[str, tuple[str, str, str]] = {
    "da2": ("geosem.teachers.da2", "build", "DA^2 SphereViT panorama radial depth -> grd_depth"),
    "dav2": ("geosem.teachers.dav2", "build",
             "Depth Anything V2: satellite relative height -> sat_height, pinhole ground depth -> grd_depth"),
    "sam3": ("geosem.teachers.sam3", "build", "SAM3 text-prompted semantics -> grd_sem / sat_sem"),
}


@dataclass
class TeacherOptions:
    """Everything a teacher factory may read (the CLI fills it)."""

    view: str  # grd | sat
    camera: str  # equirect | pinhole | satellite
    weights: str  # local weights folder or file
    device: Any = "cpu"  # a resolved torch device
    source: str = ""  # DA^2: folder added to sys.path
    entry: str = ""  # DA^2: "module:attribute" of the model class or factory
    input_size: list[int] | None = None  # [H, W] the model sees (None: the teacher's default)
    prompts: dict[str, list[str]] | None = None  # SAM3: class -> text prompts
    tiles: int = 6  # SAM3: square tiles around a panorama
    prompt_batch: int = 16  # SAM3: prompts decoded together (memory only; results identical)
    max_depth_m: float = 100.0  # depth teachers: farther metric depth is invalid (sky)
    cam_height_m: float = 2.5  # depth teachers: camera height of the scale rule


def teacher_names() -> list[str]:
    return list(TEACHERS)


def build_teacher(name: str, options: TeacherOptions) -> Teacher:
    """Build a registered teacher; an unknown name lists the valid ones."""
    if name not in TEACHERS:
        known = "; ".join(f"{k} ({v[2]})" for k, v in TEACHERS.items())
        raise ValueError(f"unknown teacher {name!r}; known: {known}")
    module, factory, _ = TEACHERS[name]
    teacher = getattr(importlib.import_module(module), factory)(options)
    if not isinstance(teacher, Teacher):
        raise TypeError(f"teacher {name!r} ({module}.{factory}) does not implement the Teacher protocol")
    return teacher
