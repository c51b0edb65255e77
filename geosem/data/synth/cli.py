"""``geosem synth``: generate a synthetic cross-view data set (VIGOR, KITTI and DReSS-D layouts)."""

from __future__ import annotations

HELP = "generate the synthetic cross-view data set (VIGOR / KITTI layouts, exact targets)"


def add_arguments(parser) -> None:
    parser.add_argument("--preset", default="demo", help="tiny | demo | study | wide | bench (default: demo)")
    parser.add_argument("--out", required=True, help="output folder (gets VIGOR/, KITTI/, synth_info.json)")
    parser.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    parser.add_argument("--datasets", default="vigor,kitti",
                        help="comma-separated: vigor,kitti,dressd (dressd: the DReSS-D layout, eight cities)")
    parser.add_argument("--force", action="store_true", help="regenerate even if present")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--teacher-like", action="store_true",
                        help="also derive the teacher-like targets (<root>/targets_teacher_like) with the "
                             "default data.teacher_like parameters (data.synthetic_targets=teacher_like)")


def run(args) -> int:
    import sys

    from geosem.data.synth.generate import SynthOutputError, _parse_datasets, generate, summary
    from geosem.data.synth.presets import get_preset

    try:
        get_preset(args.preset)
        _parse_datasets(args.datasets)
    except ValueError as e:
        print(f"geosem synth: {e}", file=sys.stderr)
        return 2
    try:
        info = generate(
            args.preset,
            args.out,
            seed=args.seed,
            datasets=args.datasets,
            force=args.force,
            progress=not args.no_progress,
        )
    except SynthOutputError as e:
        print(f"geosem synth: {e}", file=sys.stderr)
        return 2
    print(summary(info))
    if args.teacher_like:
        from pathlib import Path

        from geosem.data.config import TeacherLikeConfig
        from geosem.data.synth import teacher_like
        from geosem.data.synth.generate import ROOTS

        for name in _parse_datasets(args.datasets):
            root = Path(args.out) / ROOTS[name]
            if teacher_like.is_current(root, TeacherLikeConfig()):
                print(f"  teacher-like targets in {root / teacher_like.TEACHER_LIKE_DIR}: present, skipped")
                continue
            counts = teacher_like.derive(root, TeacherLikeConfig(), name, progress=not args.no_progress)
            print(f"  teacher-like targets in {root / teacher_like.TEACHER_LIKE_DIR}: {counts}")
    return 0
