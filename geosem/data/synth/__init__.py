"""Embedded synthetic cross-view world: cities rendered into VIGOR / KITTI layouts with exact targets.

Public API: :func:`generate` (``geosem synth``), :data:`PRESETS`. See ``docs/synthetic.md``.
"""

from geosem.data.synth.generate import generate, is_generated
from geosem.data.synth.presets import PRESETS, STYLES, get_preset

__all__ = ["PRESETS", "STYLES", "generate", "get_preset", "is_generated"]
