"""The bayesart command line.

Exit codes: 0 done; 1 a stability plan found a case that is wrong; 2 bad input (a scene,
plan or data file, a key or an argument; the message names it); 130 interrupted (a
posterior run or a study continues with --resume).
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from . import __version__
from .scene import load_scene, parse_override

__all__ = ["main"]

log = logging.getLogger("bayesart")

DESCRIPTION = ("Bayesian inference of arterial wall stiffness: forward model, reduced "
               "operator, estimates, Cramér-Rao bound and posterior, from a scene file "
               "(models/) and an inference plan (inference/).")
EPILOG = ("exit codes: 0 done; 1 a stability plan found a wrong case; 2 bad input (named in "
          "the message); 130 interrupted (--resume continues a posterior run or a study)")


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
    from .plan import load_plan

    plan = load_plan(args.plan) if args.plan else None  # before any numerics
    scene = _scene(args)
    out = Path(args.out) if args.out else Path("out") / scene.name
    report = run_bench(scene, out, repeats=args.repeats, rom_tests=args.rom_tests,
                       rom_tol=args.rom_tol, ladder=not args.no_ladder,
                       ladder_thetas=args.ladder_thetas, plan=plan)
    for line in report["lines"]:
        print(line)
    print(f"wrote {out / 'bench.json'}")
    return 0


def _reduce(args) -> int:
    from .io import write_json
    from .reduced import ReducedOperator
    from .reduced.offline import stage_summary

    scene = _scene(args)
    out = Path(args.out) if args.out else Path("out") / scene.name
    params = tuple(args.parameters.split(","))
    rom = ReducedOperator.build(scene, parameters=params, tol=args.tol,
                                progress=lambda line: log.info(f"  {line}"))
    r = rom.report
    summary = {"scene": scene.name, "parameters": list(params), "tol": args.tol,
               "basis_size": rom.size, "affine_terms": rom.n_terms, **r}
    where = (f"loaded from the cache in {r['cached_load_s']:.2f} s" if "cached_load_s" in r
             else f"built in {r['offline_build_s']:.0f} s")
    print(f"bayesart reduce: {scene.name}: basis {rom.size}, {rom.n_terms} affine term(s), "
          f"training bound {r['training_bound']:.1e} (relative energy error), {where}")
    line = stage_summary(r)
    if line:
        print(line)
    write_json(out / "reduce.json", summary)
    print(f"wrote {out / 'reduce.json'}")
    return 0


def _run(args) -> int:
    from .plan import load_plan
    from .run import run_plan

    scene_sets, plan_sets = _split_sets(args.set)
    if args.data is not None:
        plan_sets.update({"data.source": "file", "data.file": args.data})
    plan = load_plan(args.plan, plan_sets).with_scene_values(  # --set wins
        dict(parse_override(t) for t in scene_sets))
    args.set = []  # the plan applies the scene keys, its own and --set's
    scene = _scene(args)
    out = Path(args.out) if args.out else Path("out") / scene.name / plan.name
    log.info(f"bayesart run: scene {scene.name}, plan {plan.name} -> {out}")
    done = run_plan(scene, plan, out, resume=args.resume, scheduler=args.scheduler,
                    workers=args.workers, progress=args.progress)
    if done.kind == "calibration":
        print(f"calibration: {done.summary['verdict']}")
    inside = done.summary.get("truth_inside_95")
    if inside:
        print("truth inside the 95 % intervals: " + "; ".join(
            f"{p} HDI {'yes' if v['hdi'] else 'no'}, equal-tailed {'yes' if v['eti'] else 'no'}"
            for p, v in inside.items()))
    print(f"report: {done.report}")
    return 1 if done.kind == "stability" and not done.passed else 0  # a wrong case: status 1


def _split_sets(sets: list[str]) -> tuple[list[str], dict[str, object]]:
    """``--set`` overrides: the scene's (as given) and the plan's (parsed)."""
    from .plan import PLAN_SCHEMA, plan_keys
    from .scene.schema import did_you_mean, scene_keys

    plan_sections = {"parameters", *PLAN_SCHEMA}
    scene_sets, plan_sets = [], {}
    for text in sets:
        key, value = parse_override(text)
        section = key.split(".")[0]
        if section not in plan_sections and key not in scene_keys():  # of neither: the nearest
            raise ValueError(f"--set {text}: unknown key `{key}`"
                             + (did_you_mean(key, [*scene_keys(), *plan_keys()])
                                or "; keys look like `section.key`, e.g. "
                                   "`wall.shear_modulus.G_s` or `sampler.walkers`"))
        if section in plan_sections:
            plan_sets[key] = value
        else:
            scene_sets.append(text)
    return scene_sets, plan_sets


def _check_address(host: str, port: int) -> None:
    """Refuse a port outside 1..65535 or a host this machine cannot listen on, by name."""
    import socket

    if not 1 <= port <= 65535:
        raise ValueError(f"`--port` must be in [1, 65535], but got {port}")
    try:
        with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET) as s:
            s.bind((host, 0))
    except (OSError, UnicodeError) as exc:
        raise ValueError(f"`--host` {host!r} is not an address of this machine to listen on "
                         f"({exc}); 127.0.0.1 (the default) or 0.0.0.0 for every interface"
                         ) from None


def _serve(args) -> int:
    from .plan import load_plan

    try:
        from .serve import models_for, serve
    except ModuleNotFoundError as exc:  # the optional dependency
        raise ValueError(f"`bayesart serve` needs the {exc.name} package: pip install "
                         "'bayesart[serve]'") from exc
    _check_address(args.host, args.port)  # before the reduced operator is built
    scene_sets, plan_sets = _split_sets(args.set)
    plan = load_plan(args.plan, plan_sets)
    args.set = scene_sets
    scene = _scene(args)
    models = models_for(scene, plan, data=args.data, say=lambda s: log.info(f"  {s}"))
    log.info(f"bayesart serve: scene {scene.name}, plan {plan.name}: UM-Bridge models "
             + ", ".join(m.name for m in models) + f" on {args.host}:{args.port}")
    serve(models, port=args.port, host=args.host)
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of the ``bayesart`` command."""
    parser = argparse.ArgumentParser(prog="bayesart", description=DESCRIPTION, epilog=EPILOG)
    parser.add_argument("--version", action="version", version=f"bayesart {__version__}")
    loud = parser.add_mutually_exclusive_group()
    loud.add_argument("-q", "--quiet", action="store_true",
                      help="print only warnings and errors (no progress lines or bars)")
    loud.add_argument("-v", "--verbose", action="store_true", help="print debugging detail")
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
    p.add_argument("--rom-tests", type=int, default=50,
                   help="random parameters at which the reduced operator is checked against "
                        "the full-order one (0: no reduced-operator figures)")
    p.add_argument("--rom-tol", type=float, default=1e-6,
                   help="greedy target of the reduced operator (default 1e-6)")
    p.add_argument("--no-ladder", action="store_true",
                   help="skip the fidelity ladder (error vs time against a fine full-order model)")
    p.add_argument("--ladder-thetas", type=int, default=3,
                   help="random parameters at which each rung of the ladder is compared "
                        "(largest error reported; default 3)")
    p.add_argument("--plan", default=None,
                   help="benchmark the reduced operator of this plan: its free parameters, "
                        "its priors' box, its [reduced] options and scene keys (no ladder)")
    p.set_defaults(func=_bench)
    p = sub.add_parser("reduce", help="build (or load) the reduced-order operator and report it")
    scene_args(p)
    p.add_argument("--parameters", default="G_s,alpha",
                   help="free parameters, comma separated (default G_s,alpha)")
    p.add_argument("--tol", type=float, default=1e-6,
                   help="greedy target: bound on the relative energy error (default 1e-6)")
    p.set_defaults(func=_reduce)
    p = sub.add_parser("run", help="run an inference plan on a scene (the main job)")
    p.add_argument("scene", help="scene file (TOML), e.g. models/coronary.toml")
    p.add_argument("plan", help="inference plan (TOML), e.g. inference/posterior.toml")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a scene or plan key, e.g. --set sampler.walkers=64 "
                        "--set measurements.snr_db_velocity=20")
    p.add_argument("--out", help="output folder (default out/<scene name>/<plan name>)")
    p.add_argument("--data", metavar="FILE",
                   help="measured data (CSV, NPZ, VTU/VTK/VTP) instead of synthetic ones: the "
                        "plan's data.source = 'file', data.file = FILE")
    p.add_argument("--resume", action="store_true",
                   help="continue an interrupted run in the output folder (the sampler's "
                        "checkpoint, or a study's finished trials)")
    p.add_argument("--scheduler", metavar="ADDRESS",
                   help="study plans: run the trials on this dask scheduler, e.g. "
                        "tcp://127.0.0.1:8786 (default: a LocalCluster on this machine)")
    p.add_argument("--workers", type=int, metavar="N",
                   help="study plans: LocalCluster workers (default: one per core; 0 runs the "
                        "trials in this process)")
    p.set_defaults(func=_run)
    p = sub.add_parser("serve", help="serve the reduced operator to UM-Bridge clients (needs "
                                     "the umbridge package)")
    p.add_argument("scene", help="scene file (TOML), e.g. models/coronary.toml")
    p.add_argument("plan", help="inference plan (TOML): the free parameters, their priors and "
                                "box, the noise treatment, the reduced operator's tol")
    p.add_argument("--data", metavar="FILE",
                   help="measured data (CSV, NPZ, VTU/VTK/VTP): the forward model predicts its rows "
                        "and a 'posterior' model gives their log posterior density")
    p.add_argument("--port", type=int, default=4242, help="TCP port (default 4242)")
    p.add_argument("--host", default="127.0.0.1",
                   help="interface to listen on (default 127.0.0.1, this machine only; "
                        "0.0.0.0 for every interface: the server has no authentication)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a scene or plan key")
    p.set_defaults(func=_serve)
    return parser


class _Stdout(logging.Handler):
    """Log records as plain lines on the current ``sys.stdout``."""

    def emit(self, record: logging.LogRecord) -> None:
        try:
            print(self.format(record), file=sys.stdout, flush=True)
        except Exception:  # noqa: BLE001 - logging must not raise
            self.handleError(record)


def _configure_logging(quiet: bool, verbose: bool) -> None:
    root = logging.getLogger("bayesart")
    for h in [h for h in root.handlers if isinstance(h, _Stdout)]:
        root.removeHandler(h)
    root.addHandler(_Stdout())
    root.setLevel(logging.WARNING if quiet else logging.DEBUG if verbose else logging.INFO)
    root.propagate = False


def main(argv: list[str] | None = None) -> int:
    """Run the command line; return the exit code (see the module notes)."""
    args = build_parser().parse_args(argv)
    _configure_logging(args.quiet, args.verbose)
    args.progress = not args.quiet and sys.stderr.isatty()
    try:
        return args.func(args)
    except (ValueError, FileNotFoundError) as exc:
        print(f"bayesart: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("bayesart: interrupted; `bayesart run ... --resume` continues a posterior run "
              "or a study", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
