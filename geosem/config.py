"""Typed experiment configuration: defaults live next to the code, YAML files only override.

A config is the structured :class:`Config` (sections ``run``, ``data``, ``model``, ``loss``,
``train``, ``eval``) merged with a YAML file (which may name a ``base:`` YAML file it extends,
relative to itself) and ``key=value`` overrides. A mistyped key fails at start-up with the
list of valid keys at that level.

The experiment configs are the top-level ``configs/*.yaml`` (study files in ``configs/studies/``),
shipped inside the package by ``pip install .`` (:data:`CONFIG_DIR`, :data:`STUDY_DIR`):
``--config`` takes a file path, a shipped config's name (``tiny``, ``vigor_cross_unknown_gs_fg2``)
or the ``configs/<name>.yaml`` spelling from any directory (see :func:`resolve_config_path`).
"""

from __future__ import annotations

import subprocess
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, ListConfig, OmegaConf
from omegaconf.errors import ConfigAttributeError, ConfigKeyError, ValidationError

from geosem.data.config import DataConfig
from geosem.losses.config import LossConfig
from geosem.models.config import ModelConfig
from geosem.train.config import EvalConfig, TrainConfig


@dataclass
class RunConfig:
    name: str = "run"  # run name, used for the run directory
    out_dir: str = "runs"  # parent folder of run directories
    seed: int = 0  # seeds python, numpy, torch and the device RNGs
    device: str = "auto"  # auto | npu | cuda | cpu (with an index: npu:3)
    deterministic: bool = False  # deterministic kernels; also exports HCCL_DETERMINISTIC=true
    threads: int = 0  # > 0: torch's intra-op CPU threads (torch.set_num_threads); 0: torch's default
    # process-group timeout (s) of a multi-process run: a collective waiting longer on a hung peer
    # raises on every rank that waits (docs/reliability.md); 0: 300 s on CPU (gloo), 1800 s on cuda / npu
    dist_timeout_s: float = 0.0


@dataclass
class Config:
    run: RunConfig = field(default_factory=RunConfig)
    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)


class ConfigError(ValueError):
    """A config file or override that does not fit the typed defaults."""


_PACKAGED_CONFIGS = Path(__file__).resolve().parent / "configs"  # an install: the package data
_CHECKOUT_CONFIGS = Path(__file__).resolve().parents[1] / "configs"  # a source checkout / editable install
# the shipped experiment configs: the top-level configs/ of the checkout, mapped into the package
# as geosem/configs/ by `pip install .` (pyproject.toml's package-dir); study files apart
CONFIG_DIR = _PACKAGED_CONFIGS if _PACKAGED_CONFIGS.is_dir() else _CHECKOUT_CONFIGS
STUDY_DIR = CONFIG_DIR / "studies"
# spellings of a config's folder that name the shipped one from any working directory: the
# checkout's (configs/, configs/studies/) and the configs' former home inside the package
_SHIPPED_SPELLINGS = (Path("configs"), Path("configs/studies"), Path("geosem/configs"))


def config_names() -> list[str]:
    """Names of the shipped training configs (``tiny``, ``demo``, ``vigor_cross_unknown_gs_fg2``, ...)."""
    return sorted(p.stem for p in CONFIG_DIR.glob("*.yaml"))


def study_names() -> list[str]:
    """Names of the shipped study files (``study_smoke``, ``study_ablation``, ...)."""
    return sorted(p.stem for p in STUDY_DIR.glob("*.yaml"))


KINDS = ("train", "study")  # what a --config names: a training config or a study file


def training_config_names() -> list[str]:
    """The shipped training configs a user picks from (``*_base`` files only extend others)."""
    return [n for n in config_names() if not n.endswith("_base")]


def resolve_config_path(spec: str | Path, kind: str = "train") -> Path:
    """The YAML file ``spec`` names.

    In order: an existing file; a shipped config's or study file's name (``tiny``,
    ``tiny.yaml``, ``study_smoke``); a missing ``configs/<name>.yaml`` /
    ``configs/studies/<name>.yaml`` relative to the working directory or the source checkout
    (also the former ``geosem/configs/<name>.yaml``) -> the shipped file of that name. Anything
    else is a ConfigError with the closest names ("did you mean") and the shipped names of
    ``kind`` (``train``: training configs; ``study``: study files).
    """
    path = Path(spec)
    if path.is_file():
        return path
    name = path.name if path.suffix in (".yaml", ".yml") else path.name + ".yaml"
    bare = len(path.parts) == 1
    parent = path.parent.resolve()
    old_home = parent in (_CHECKOUT_CONFIGS, _CHECKOUT_CONFIGS / "studies") or any(
        parent == (Path.cwd() / s).resolve() or (not path.is_absolute() and path.parent == s)
        for s in _SHIPPED_SPELLINGS)
    if bare or old_home:
        for shipped in (CONFIG_DIR / name, STUDY_DIR / name):
            if shipped.is_file():
                return shipped
    raise ConfigError(_not_found(str(spec), Path(name).stem, kind))


def _not_found(spec: str, stem: str, kind: str) -> str:
    import difflib

    names, folder, what = ((study_names(), STUDY_DIR, "study file") if kind == "study"
                           else (training_config_names(), CONFIG_DIR, "training config"))
    close = difflib.get_close_matches(stem, names, n=3, cutoff=0.6)
    other = "training config" if kind == "study" else "study file"
    near_other = difflib.get_close_matches(stem, study_names() if kind != "study" else config_names(),
                                           n=1, cutoff=0.8)
    hint = f" Did you mean {' or '.join(close)}?" if close else ""
    if not close and near_other:
        hint = (f" {near_other[0]} is a {other}: "
                f"geosem {'study' if kind != 'study' else 'train'} --config {near_other[0]}.")
    return (f"config {spec!r} not found: neither a file nor a shipped {what}.{hint} "
            f"Shipped {what}s ({folder}): {', '.join(names)}")


def check_kind(node: Any, path: Path, kind: str) -> None:
    """A ConfigError when a study file is given where a training config is expected, or back."""
    is_study = isinstance(node, DictConfig) and "variants" in node
    stem = path.stem
    if kind == "train" and is_study:
        raise ConfigError(f"{path} is a study file (variants x seeds), not a training config: "
                          f"run it with geosem study --config {stem}")
    if kind == "study" and isinstance(node, DictConfig) and not is_study:
        raise ConfigError(f"{path} is a training config, not a study file (it has no 'variants'): "
                          f"train it with geosem train --config {stem}, or list it as a study's variant")


def _valid_keys(node: Any, dotted: str) -> list[str]:
    parts = [p for p in dotted.split(".")[:-1] if p]
    for p in parts:
        if not isinstance(node, DictConfig) or p not in node:
            break
        node = node[p]
    return sorted(node.keys()) if isinstance(node, DictConfig) else []


def upgrade_legacy_keys(node: Any, source: str) -> Any:
    """Keys renamed since a config (or a checkpoint's ``config.yaml``) was written, mapped onto
    their successors so old runs still load: ``model.encoder.imagenet_norm: true|false`` ->
    ``model.encoder.input_norm: imagenet|fg2_unit`` (issue 25). A file giving both is refused."""
    enc = node.get("model", {}).get("encoder") if isinstance(node, DictConfig) else None
    if isinstance(enc, DictConfig) and "imagenet_norm" in enc:
        if "input_norm" in enc:
            raise ConfigError(f"{source}: model.encoder gives both imagenet_norm (old) and input_norm; "
                              f"keep input_norm")
        old = bool(enc.pop("imagenet_norm"))
        enc["input_norm"] = "imagenet" if old else "fg2_unit"
    return node


def _merge(base: DictConfig, other: Any, source: str) -> DictConfig:
    other = upgrade_legacy_keys(other, source)
    try:
        return OmegaConf.merge(base, other)
    except (ConfigKeyError, ConfigAttributeError) as e:
        key = getattr(e, "full_key", None) or str(e)
        valid = _valid_keys(base, key)
        raise ConfigError(f"{source}: unknown key '{key}'; valid keys here: {', '.join(valid)}") from e
    except ValidationError as e:
        key = getattr(e, "full_key", "?")
        raise ConfigError(f"{source}: bad value for '{key}': {e.msg}") from e


def _read_yaml(path: Path, seen: tuple[Path, ...] = ()) -> list[tuple[DictConfig, str]]:
    """The YAML chain ``[base..., path]`` as (config, source) pairs."""
    if not path.is_file():
        raise ConfigError(f"config file not found: {path}")
    if path.resolve() in seen:
        raise ConfigError(f"{path}: circular 'base:' chain")
    try:
        node = OmegaConf.load(path)
    except Exception as e:  # yaml syntax errors carry the line number in their text
        raise ConfigError(f"{path}: cannot parse YAML: {e}") from e
    if not isinstance(node, DictConfig):
        raise ConfigError(f"{path}: expected a mapping at the top level")
    check_kind(node, path, "train")
    chain: list[tuple[DictConfig, str]] = []
    base = node.pop("base", None)
    if base is not None:
        chain = _read_yaml((path.parent / str(base)), seen + (path.resolve(),))
    return chain + [(node, str(path))]


def load_config(path: str | Path | None = None, overrides: list[str] | None = None) -> DictConfig:
    """Typed defaults <- YAML chain <- ``key=value`` overrides; returns a read-only config."""
    cfg = OmegaConf.structured(Config)
    if path is not None:
        for node, source in _read_yaml(resolve_config_path(path)):
            cfg = _merge(cfg, node, source)
    for item in overrides or []:
        if "=" not in item:
            raise ConfigError(f"override '{item}': expected key=value")
        key, _ = item.split("=", 1)
        if OmegaConf.select(cfg, key, default="__missing__") == "__missing__":
            raise ConfigError(
                f"override '{item}': unknown key '{key}'; valid keys here: "
                + ", ".join(_valid_keys(cfg, key))
            )
        cfg = _merge(cfg, OmegaConf.from_dotlist([item]), f"override '{item}'")
    OmegaConf.resolve(cfg)
    check_choices(cfg)
    check_values(cfg)
    OmegaConf.set_readonly(cfg, True)
    return cfg


# Enumerated keys whose valid values a component registry knows. The typed config never imports
# the models it configures: geosem.models.registry adds its registries here when it is imported
# (the CLI and the model builder import it), so ``model.backend`` & co. are checked at load time
# there; without it a bad name fails when the model is built, with the same list.
_CHOICE_SOURCES: dict[str, Callable[[], list[str]]] = {}


def add_choices(key: str, source: Callable[[], list[str]]) -> None:
    """Check ``key`` (``model.backend``) against ``source()`` (read lazily) whenever a config loads."""
    _CHOICE_SOURCES[key] = source


def _class_choices(node: Any, prefix: str = "") -> dict[str, tuple[str, ...]]:
    """``CHOICES`` class tables of the structured sections, by full key (``data.orientation``)."""
    out: dict[str, tuple[str, ...]] = {}
    if not isinstance(node, DictConfig):
        return out
    kind = OmegaConf.get_type(node)
    for key, values in (getattr(kind, "CHOICES", None) or {}).items():
        out[prefix + key] = tuple(values)
    for key in node:
        if isinstance(node[key], DictConfig):
            out.update(_class_choices(node[key], f"{prefix}{key}."))
    return out


_YAML_BOOLS = {"False": "no", "True": "yes"}  # `key=no` arrives as the string 'False'


def check_choices(cfg: DictConfig) -> None:
    """A ConfigError naming the key and its valid values for any enumerated key set to another
    value (``data.orientation=unkown``, ``train.mixed_precision=fp16``, ``run.device=tpu``)."""
    from devices.resolve import parse_device_spec

    try:
        parse_device_spec(cfg.run.device)
    except ValueError as e:
        raise ConfigError(f"run.device: {e}") from None
    tables: dict[str, Any] = {**_class_choices(cfg), **_CHOICE_SOURCES}
    for key, values in tables.items():
        value = OmegaConf.select(cfg, key, default=None)
        if value is None:
            continue
        valid = values() if callable(values) else values
        if str(value) in _YAML_BOOLS and _YAML_BOOLS[str(value)] in valid:  # YAML 1.1 read `no` as False
            OmegaConf.update(cfg, key, _YAML_BOOLS[str(value)])
            continue
        if str(value) not in valid:
            raise ConfigError(f"{key}={value!r} is not a valid value; known: {', '.join(map(str, valid))}")


_SIZES = ("data.grd_size", "data.sat_size")  # [H, W] in pixels
_NON_NEGATIVE = {"train.max_steps": "0: train by train.epochs", "train.epochs": "the number of epochs",
                 "run.dist_timeout_s": "0: the default of the device"}


def check_values(cfg: DictConfig) -> None:
    """A ConfigError for values no run can use, before anything is written: an image size that is
    not two positive integers (``data.grd_size=[32]``, ``[0,0]``), a negative step / epoch count."""
    for key in _SIZES:
        value = OmegaConf.select(cfg, key, default=None)
        if value is None:
            continue
        vals = list(value) if isinstance(value, ListConfig) else [value]
        if len(vals) != 2 or not all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in vals):
            raise ConfigError(f"{key}={vals}: expected [H, W], two positive integers (pixels)")
    for key, meaning in _NON_NEGATIVE.items():
        value = OmegaConf.select(cfg, key, default=None)
        if value is not None and value < 0:
            raise ConfigError(f"{key}={value}: expected a number >= 0 ({meaning})")


def print_config(cfg: DictConfig) -> None:
    """The resolved config as YAML on stdout (``--print-config``)."""
    print(OmegaConf.to_yaml(cfg, resolve=True), end="")


def git_revision(cwd: str | Path | None = None) -> str:
    """``git describe --always --dirty`` of the source tree, or ``unknown``."""
    cwd = cwd or Path(__file__).resolve().parent
    try:
        out = subprocess.run(
            ["git", "describe", "--always", "--dirty", "--abbrev=12"],
            cwd=cwd, capture_output=True, text=True, timeout=10,
        )
        return out.stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def save_resolved(cfg: DictConfig, run_dir: str | Path) -> Path:
    """Write ``config.yaml`` (resolved) and ``git_revision.txt`` into ``run_dir``."""
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    path = run_dir / "config.yaml"
    path.write_text(OmegaConf.to_yaml(cfg, resolve=True))
    (run_dir / "git_revision.txt").write_text(git_revision() + "\n")
    return path


def config_diff(a: DictConfig, b: DictConfig, prefix: str = "") -> list[str]:
    """Lines ``key: a -> b`` for every leaf that differs between two configs."""
    da = OmegaConf.to_container(a, resolve=True) if isinstance(a, DictConfig) else a
    db = OmegaConf.to_container(b, resolve=True) if isinstance(b, DictConfig) else b
    return _diff(da, db, prefix)


def _diff(a: Any, b: Any, prefix: str) -> list[str]:
    if isinstance(a, dict) and isinstance(b, dict):
        out: list[str] = []
        for k in sorted(set(a) | set(b)):
            out += _diff(a.get(k, "<absent>"), b.get(k, "<absent>"), f"{prefix}{k}.")
        return out
    return [] if a == b else [f"{prefix.rstrip('.')}: {a!r} -> {b!r}"]
