"""Registries of model components; an unknown name fails with the list of valid choices.

Back ends, liftings, encoders, height modes and projectors register here (``@BACKENDS.register``)
when their modules are imported. This module imports none of them: the builder
(:mod:`geosem.models.build`) imports every registering module and builds a model; the typed
config imports neither.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any


class Registry:
    """Maps names to builders: ``@ENCODERS.register("cnn_small")`` then ``ENCODERS.get(name)``."""

    def __init__(self, kind: str) -> None:
        self.kind = kind
        self._items: dict[str, Callable[..., Any]] = {}

    def register(self, name: str) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
        def deco(obj: Callable[..., Any]) -> Callable[..., Any]:
            if name in self._items and self._items[name] is not obj:
                raise ValueError(f"{self.kind} '{name}' is registered twice")
            self._items[name] = obj
            return obj

        return deco

    def get(self, name: str, key: str = "") -> Callable[..., Any]:
        if name not in self._items:
            where = f" ({key})" if key else ""
            raise ValueError(f"unknown {self.kind} '{name}'{where}; known: {', '.join(self.names())}")
        return self._items[name]

    def names(self) -> list[str]:
        return sorted(self._items)

    def __contains__(self, name: str) -> bool:
        return name in self._items


ENCODERS = Registry("encoder")  # name -> Encoder subclass, built as cls(cfg_encoder)
HEIGHT_MODES = Registry("height mode")  # name -> HeightAggregator subclass
BACKENDS = Registry("model backend")  # name -> model class, built as cls(cfg_model, cfg)
LIFTINGS = Registry("lifting")  # name -> ground lifting class, built as cls(cfg_model, channels, grid)
PROJECTORS = Registry("projector")  # name -> builder(cfg_model, view, in_channels) of a descriptor projection
