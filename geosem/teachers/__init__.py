"""Frozen teachers that precompute the paper's pseudo-targets (``geosem targets``).

Every teacher implements :class:`geosem.teachers.base.Teacher` (``name``, ``kinds``,
``provenance()``, ``predict(image_rgb_uint8, meta)``) and is registered by name in
:data:`geosem.teachers.base.TEACHERS`; the loop in :mod:`geosem.teachers.runner` only knows that
interface, so another depth or segmentation model is one new module plus one registry line.

- ``da2``  (:mod:`.da2`): DA^2 SphereViT radial distance of panoramas -> ``grd_depth``.
- ``dav2`` (:mod:`.dav2`): Depth Anything V2; satellite relative height -> ``sat_height``,
  pinhole (KITTI) ground depth -> ``grd_depth``.
- ``sam3`` (:mod:`.sam3`): SAM3 text-prompted semantics -> ``grd_sem`` / ``sat_sem``.

Nothing here imports torch or transformers at import time. See ``docs/teachers.md``.
"""
