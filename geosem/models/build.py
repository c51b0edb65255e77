"""The model builder: imports every module that registers components, builds ``model.backend``.

The floors, bottom up: the typed config (:mod:`geosem.config`, imports no model) <- the
registries (:mod:`geosem.models.registry`, import nothing) <- the components, which register
themselves (``encoders``, ``heads``, ``fg2``, ...) <- this builder. Importing this module also
tells the config (:func:`geosem.config.add_choices`) to check ``model.backend``,
``model.encoder.name``, ``model.height_mode``, ``model.lifting`` and ``model.projector`` against the
registries when a config loads; the CLI imports it for that. Without it a bad name fails when
the model is built, with the same list of choices.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from geosem.config import add_choices
from geosem.models.registry import BACKENDS, ENCODERS, HEIGHT_MODES, LIFTINGS, PROJECTORS, Registry


def register_all() -> None:
    """Import every module that registers components (transformers stays lazily imported)."""
    import geosem.models.cross_attention  # noqa: F401
    import geosem.models.denseflow  # noqa: F401
    import geosem.models.dinov2  # noqa: F401
    import geosem.models.encoders  # noqa: F401
    import geosem.models.fg2  # noqa: F401
    import geosem.models.heads  # noqa: F401
    import geosem.models.projectors  # noqa: F401
    import geosem.models.viewbridge  # noqa: F401


def build_model(cfg: Any):
    """The model named by ``cfg.model.backend`` (``cfg`` is the full config or a ModelConfig)."""
    register_all()

    cfg_model = cfg.model if hasattr(cfg, "model") else cfg
    full = cfg if hasattr(cfg, "model") else None
    return BACKENDS.get(cfg_model.backend, "model.backend")(cfg_model, full)


def _names(registry: Registry, extra: tuple[str, ...] = ()) -> Callable[[], list[str]]:
    def get() -> list[str]:
        register_all()
        return registry.names() + list(extra)

    return get


# "toy" is the harness's test double (geosem/train/toy.py), built by geosem.train.build
add_choices("model.backend", _names(BACKENDS, ("toy",)))
add_choices("model.encoder.name", _names(ENCODERS))
add_choices("model.height_mode", _names(HEIGHT_MODES))
add_choices("model.lifting", _names(LIFTINGS))
add_choices("model.projector", _names(PROJECTORS))
