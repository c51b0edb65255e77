"""The study file (``configs/studies/study_*.yaml``): variants x seeds on one data preset.

A variant is a training config plus ``key=value`` overrides, so any option can be listed. Every
run of the study is ``<variant config> <- overrides <- preset/max_steps keys <- variant overrides
<- run.seed=<seed>``; the study's own keys (typed below, unknown keys refused with the valid ones
listed) say how each run is evaluated and diagnosed.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, get_args, get_origin, get_type_hints

from geosem.config import ConfigError

CHECKPOINT_KINDS = ("last", "best")
RANSAC_MODES = {"on": ("ransac",), "off": ("no_ransac",), "both": ("no_ransac", "ransac")}


@dataclass
class VariantSpec:
    name: str  # folder and table name (letters, digits, - _ .)
    config: str  # training config: a shipped name (synth_gs_fg2) or a path (relative to the study file)
    overrides: list[str] = field(default_factory=list)  # key=value on top of the config
    label: str = ""  # display name in tables and figures (default: name)


@dataclass
class StudyEval:
    split: str = "test"
    ransac: str = "both"  # on | off | both
    checkpoints: list[str] = field(default_factory=lambda: ["last", "best"])  # last | best
    overrides: list[str] = field(default_factory=list)  # eval.* keys (default: the config's protocol)


@dataclass
class StudyDiagnose:
    enabled: bool = True
    split: str = "val"  # the paper diagnoses the validation split
    max_samples: int = 0  # > 0: the first N samples
    checkpoints: list[str] = field(default_factory=lambda: ["best"])
    viz: int = 0  # figures of the first K samples per diagnosed checkpoint


@dataclass
class StudyBootstrap:
    resamples: int = 2000
    seed: int = 0
    confidence: float = 0.95


@dataclass
class StudyConfig:
    name: str
    variants: list[VariantSpec]
    seeds: list[int] = field(default_factory=lambda: [0, 1, 2])
    reference: str = "fg2_dagger"  # variant the differences are taken against
    # further paired differences "A - B" (variant names), reported beside the ones to the reference
    contrasts: list[str] = field(default_factory=list)
    out_dir: str = ""  # default runs/study_<name>
    preset: str = ""  # synthetic preset: data.synth_preset=<p>, data.root=data_cache/synth_<p>/VIGOR
    max_steps: int = 0  # > 0: train.max_steps=<n> for every variant
    overrides: list[str] = field(default_factory=list)  # key=value for every variant
    eval: StudyEval = field(default_factory=StudyEval)
    diagnose: StudyDiagnose = field(default_factory=StudyDiagnose)
    bootstrap: StudyBootstrap = field(default_factory=StudyBootstrap)
    source: str = ""  # the file it was read from (set by the loader)
    overrides_cli: list[str] = field(default_factory=list)  # key=value given to the loader

    def common_overrides(self) -> list[str]:
        out = []
        if self.preset:
            out += [f"data.synth_preset={self.preset}", f"data.root=data_cache/synth_{self.preset}/VIGOR"]
        if self.max_steps > 0:
            out.append(f"train.max_steps={self.max_steps}")
        return out + list(self.overrides)

    def contrast_pairs(self) -> list[tuple[str, str]]:
        """``[(a, b), ...]`` of ``contrasts`` (``"a - b"``)."""
        return [tuple(x.strip() for x in c.split(" - ")) for c in self.contrasts]

    def variant(self, name: str) -> VariantSpec:
        for v in self.variants:
            if v.name == name:
                return v
        raise ConfigError(
            f"{self.source}: no variant {name!r}; variants: {', '.join(v.name for v in self.variants)}"
        )


def _build(cls, value: Any, where: str):
    """A dataclass (or list / scalar) from plain YAML data, refusing unknown keys and bad types."""
    if dataclasses.is_dataclass(cls):
        if not isinstance(value, dict):
            raise ConfigError(
                f"{where}: expected a mapping of {', '.join(f.name for f in dataclasses.fields(cls))}"
            )
        hints = get_type_hints(cls)
        names = [f.name for f in dataclasses.fields(cls) if f.name not in ("source", "overrides_cli")]
        unknown = sorted(set(value) - set(names))
        if unknown:
            raise ConfigError(f"{where}: unknown key(s) {', '.join(unknown)}; valid keys: {', '.join(names)}")
        required = [
            f.name
            for f in dataclasses.fields(cls)
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
        ]
        missing = [k for k in required if k not in value]
        if missing:
            raise ConfigError(f"{where}: missing required key(s) {', '.join(missing)}")
        return cls(**{k: _build(hints[k], v, f"{where}.{k}") for k, v in value.items()})
    if get_origin(cls) is list:
        if not isinstance(value, list):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        (item,) = get_args(cls)
        return [_build(item, v, f"{where}[{i}]") for i, v in enumerate(value)]
    if cls is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if not isinstance(value, cls) or (cls is int and isinstance(value, bool)):
        raise ConfigError(f"{where}: expected {cls.__name__}, got {value!r}")
    return value


def _validate(s: StudyConfig) -> StudyConfig:
    where = s.source
    names = [v.name for v in s.variants]
    if not names:
        raise ConfigError(f"{where}: variants: list at least one variant")
    bad = [n for n in names if not n or any(not (ch.isalnum() or ch in "-_.") for ch in n)]
    if bad or len(set(names)) != len(names):
        raise ConfigError(f"{where}: variant names must be unique and use letters, digits, - _ . ({names})")
    if s.reference not in names:
        raise ConfigError(
            f"{where}: reference {s.reference!r} is not a variant; variants: {', '.join(names)}"
        )
    for c in s.contrasts:
        pair = [x.strip() for x in c.split(" - ")]
        if len(pair) != 2 or any(x not in names for x in pair) or pair[0] == pair[1]:
            raise ConfigError(
                f"{where}: contrasts: {c!r} is not 'A - B' with two different variants; "
                f"variants: {', '.join(names)}"
            )
    if not s.seeds or len(set(s.seeds)) != len(s.seeds):
        raise ConfigError(f"{where}: seeds must be a non-empty list of distinct integers, got {s.seeds}")
    if s.eval.ransac not in RANSAC_MODES:
        raise ConfigError(
            f"{where}: eval.ransac={s.eval.ransac!r}; expected one of {', '.join(RANSAC_MODES)}"
        )
    for key, kinds in (
        ("eval.checkpoints", s.eval.checkpoints),
        ("diagnose.checkpoints", s.diagnose.checkpoints),
    ):
        wrong = [k for k in kinds if k not in CHECKPOINT_KINDS] or ([] if kinds else ["(empty)"])
        if wrong:
            raise ConfigError(f"{where}: {key}: {wrong}; expected a list of {', '.join(CHECKPOINT_KINDS)}")
    for key, split in (("eval.split", s.eval.split), ("diagnose.split", s.diagnose.split)):
        if split not in ("train", "val", "test"):
            raise ConfigError(f"{where}: {key}={split!r}; expected train | val | test")
    if s.bootstrap.resamples < 2000:
        raise ConfigError(f"{where}: bootstrap.resamples={s.bootstrap.resamples}; use at least 2000")
    return s


def load_study(path: str | Path, overrides: list[str] | None = None) -> StudyConfig:
    """Read and check a study file (a shipped name like ``study_smoke`` or a path), with
    ``key=value`` overrides of its own keys (``max_steps=2``, ``seeds=[0]``, ``diagnose.viz=0``)."""
    from omegaconf import OmegaConf

    from geosem.config import check_kind, resolve_config_path

    p = resolve_config_path(path, kind="study")
    try:
        node = OmegaConf.load(p)
    except Exception as e:
        raise ConfigError(f"{p}: cannot parse YAML: {e}") from e
    check_kind(node, p, "study")
    for item in overrides or []:
        if "=" not in item:
            raise ConfigError(f"study override '{item}': expected key=value")
        try:
            node = OmegaConf.merge(node, OmegaConf.from_dotlist([item]))
        except Exception as e:
            raise ConfigError(f"study override '{item}': {e}") from e
    data = OmegaConf.to_container(node, resolve=True)
    study = _build(StudyConfig, data, str(p) + (f" (with {' '.join(overrides)})" if overrides else ""))
    study.source = str(p)
    study.overrides_cli = list(overrides or [])
    return _validate(study)


def variant_config_path(study: StudyConfig, v: VariantSpec) -> Path:
    """The variant's training config: a path relative to the study file, else a shipped name."""
    from geosem.config import resolve_config_path

    beside = Path(study.source).parent / v.config
    return beside if beside.is_file() else resolve_config_path(v.config)


@dataclass
class Run:
    """One (variant, seed) of a study: its run folder and resolved training config."""

    variant: VariantSpec
    seed: int
    dir: Path
    cfg: object  # the resolved training config

    @property
    def key(self) -> str:
        return f"{self.variant.name}/seed{self.seed}"


def _output_dir(run: Run, command: str, kind: str, split: str) -> Path:
    """``<run>/<command>/<kind>_<split as evaluated>/``, the layout of ``geosem eval`` / ``diagnose``
    (docs/training.md, "Output names"); a study made before that layout keeps its
    ``<run>/<command>_<kind>_<split>/`` folders."""
    from geosem.data.build import split_label

    new = run.dir / command / f"{kind}_{split_label(run.cfg.data, split)}"
    old = run.dir / f"{command}_{kind}_{split}"
    return old if old.is_dir() and not new.is_dir() else new


def eval_dir(study: StudyConfig, run: Run, kind: str) -> Path:
    """Where the study's evaluation of ``run``'s ``kind`` (last / best) checkpoint goes."""
    return _output_dir(run, "eval", kind, study.eval.split)


def diagnose_dir(study: StudyConfig, run: Run, kind: str) -> Path:
    """Where the study's diagnosis of ``run``'s ``kind`` checkpoint goes."""
    return _output_dir(run, "diagnose", kind, study.diagnose.split)


def run_overrides(study: StudyConfig, v: VariantSpec, seed: int) -> list[str]:
    return (
        study.common_overrides() + list(v.overrides) + [f"run.seed={seed}", f"run.name={v.name}_seed{seed}"]
    )
