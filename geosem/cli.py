"""The ``geosem`` command line.

Each subcommand lives in its own module exposing ``HELP`` (one line), ``add_arguments(parser)``
and ``run(args) -> int``. Only modules that are present are listed, so ``geosem --help`` shows
only subcommands that work. ``TORCH_DEVICE_BACKEND_AUTOLOAD=0`` is set before anything can
import torch (see ``devices``). The CLI imports the model builder (:mod:`geosem.models.build`), so
every config it loads has its ``model.*`` component names checked against the registries.
"""

from __future__ import annotations

import os

os.environ.setdefault("TORCH_DEVICE_BACKEND_AUTOLOAD", "0")

import argparse  # noqa: E402
import importlib  # noqa: E402
import importlib.util  # noqa: E402
import sys  # noqa: E402

# the model builder: registers the model.* choices (backend, encoder, ...) checked when a config loads
import geosem.models.build  # noqa: E402, F401

# subcommand -> module; listed in the order users meet them
COMMANDS = {
    "env": "devices.cli_env",
    "doctor": "geosem.doctor",
    "synth": "geosem.data.synth.cli",
    "check-data": "geosem.data.check",
    "targets": "geosem.teachers.cli",
    "pretrain-encoder": "geosem.models.cli_pretrain",
    "train": "geosem.train.cli_train",
    "eval": "geosem.train.cli_eval",
    "bench": "geosem.train.cli_bench",
    "diagnose": "geosem.analysis.cli_diagnose",
    "compare": "geosem.analysis.cli_compare",
    "study": "geosem.analysis.cli_study",
    "compare-runs": "geosem.train.compare_runs",
    "replay": "geosem.train.replay",
    "demo": "geosem.train.demo",
}


def _available() -> dict[str, str]:
    out = {}
    for name, mod in COMMANDS.items():
        try:
            if importlib.util.find_spec(mod) is not None:
                out[name] = mod
        except ModuleNotFoundError:
            continue
    return out


def _version() -> str:
    from geosem import __version__

    return f"geosem {__version__}"


def build_parser() -> tuple[argparse.ArgumentParser, dict[str, object]]:
    parser, modules, _ = _build()
    return parser, modules


def _build() -> tuple[argparse.ArgumentParser, dict[str, object], dict[str, argparse.ArgumentParser]]:
    parser = argparse.ArgumentParser(
        prog="geosem", description="GeoSem-BEV: satellite-ground localization training harness."
    )
    parser.add_argument("--version", action="version", version=_version())
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    modules: dict[str, object] = {}
    parsers: dict[str, argparse.ArgumentParser] = {}
    for name, modname in _available().items():
        mod = importlib.import_module(modname)
        p = sub.add_parser(name, help=mod.HELP, description=mod.HELP)
        mod.add_arguments(p)
        modules[name], parsers[name] = mod, p
    return parser, modules, parsers


def main(argv: list[str] | None = None) -> int:
    parser, modules, parsers = _build()
    args, extra = parser.parse_known_args(argv)
    if not args.command:
        parser.print_help()
        return 2
    if extra and isinstance(getattr(args, "overrides", None), list):
        # argparse takes one run of positionals: `k=v --flag k2=v2` leaves k2=v2 over; they are
        # overrides too, in the order given
        more = [a for a in extra if "=" in a and not a.startswith("-")]
        args.overrides += more
        extra = [a for a in extra if a not in more]
    if extra:  # reported by the subcommand's parser, with the subcommand's usage
        parsers[args.command].error(f"unrecognized arguments: {' '.join(extra)}")
    code = 1  # an exception escaping the command: Python prints it and exits 1
    try:
        code = int(modules[args.command].run(args) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        code = 130
    finally:
        if argv is None:  # the process's own command: every exit path ends it (geosem/exits.py)
            from geosem.exits import arm_exit_watchdog, reap_children

            reap_children()
            arm_exit_watchdog(code)
    return code


if __name__ == "__main__":
    sys.exit(main())
