"""The ``bayesart`` command line."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .scene import load_scene, parse_override

__all__ = ["main"]


def _scene(args):
    overrides = dict(parse_override(s) for s in args.set)
    return load_scene(args.scene, overrides)


def _forward(args) -> int:
    from .forward import run_forward

    scene = _scene(args)
    out = Path(args.out) if args.out else Path("out") / scene.name
    report = run_forward(scene, out)
    print(f"bayesart forward: {scene.name}: {report['dofs']} solid unknowns, "
          f"max wall displacement {report['max_wall_displacement']:.4e} m at "
          f"{report['peak_pressure']:.0f} Pa, {report['wall_time_s']:.1f} s")
    fields = "solid.vtu" + (", flow.vtu" if report["flow_dofs"] else "")
    print(f"wrote {out / 'forward.json'} and {fields} in {out}")
    return 0


def _bench(args) -> int:
    from .bench import run_bench

    scene = _scene(args)
    out = Path(args.out) if args.out else Path("out") / scene.name
    report = run_bench(scene, out, repeats=args.repeats)
    for line in report["lines"]:
        print(line)
    print(f"wrote {out / 'bench.json'}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of the ``bayesart`` command."""
    parser = argparse.ArgumentParser(prog="bayesart", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    def scene_args(p):
        p.add_argument("scene", help="scene file (TOML), e.g. models/coronary.toml")
        p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                       help="override a scene key, e.g. --set wall.shear_modulus.G_s=1.2e7")
        p.add_argument("--out", help="output folder (default out/<scene name>)")

    p = sub.add_parser("forward", help="solve the forward model of a scene")
    scene_args(p)
    p.set_defaults(func=_forward)
    p = sub.add_parser("bench", help="benchmark the forward model and print its figures")
    scene_args(p)
    p.add_argument("--repeats", type=int, default=5, help="timing repeats (median reported)")
    p.set_defaults(func=_bench)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the command line; return the exit code."""
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (ValueError, FileNotFoundError) as exc:
        print(f"bayesart: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
