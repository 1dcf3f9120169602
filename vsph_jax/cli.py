"""The ``vsph`` command.

``vsph list`` names the scenes; ``vsph run SCENE`` runs one (SCENE is a preset name
or a TOML file) and writes frames (.npz and .vtu), ``summary.json`` and a PNG of the
final state. Heavy imports (jax, jax-md) happen only inside the commands, so
``vsph --help`` answers at once. Bad input prints one line naming the field and
value and exits with status 2 (``--debug`` shows the traceback); a run that fails
writes its last good state and the reason to ``summary.json`` and exits with 3.
"""
from __future__ import annotations

import argparse
import sys

SCENE_LINES = None  # filled lazily from vsph_jax.scenes


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="vsph", description="Differentiable variational SPH (Kulasegaram & Bonet).")
    p.add_argument("--debug", action="store_true", help="show tracebacks on errors")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    sub.add_parser("list", help="list the scenes")
    run = sub.add_parser("run", help="run a scene")
    run.add_argument("scene", help="a preset name (see 'vsph list') or a scene .toml file")
    run.add_argument("--method", default="wcsph", choices=["wcsph", "isph"],
                     help="wcsph: explicit weakly compressible (eq. 10); isph: the projection")
    run.add_argument("--dx", type=float, help="particle spacing (m)")
    run.add_argument("--t-end", type=float, help="end time (s)")
    run.add_argument("--out", default=None, help="output folder (default runs/SCENE)")
    run.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                     help="override a scene field, e.g. --set viscosity=0.02 (repeatable)")
    run.add_argument("--dtype", default="float32", choices=["float32", "float64"])
    run.add_argument("--frame-interval", type=float, help="time between frames (s)")
    run.add_argument("--neighbor-format", default="sparse", choices=["dense", "sparse"],
                     help="jax-md neighbour-list format (sparse measured faster for the explicit step)")
    run.add_argument("--no-vtk", action="store_true", help="write .npz frames only")
    run.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    return p


def _fail(msg: str, debug: bool, code: int = 2):
    if debug:
        raise
    print(f"vsph: error: {msg}", file=sys.stderr)
    return code


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    if args.command is None:
        _parser().print_help()
        return 0
    try:
        if args.command == "list":
            return _list()
        return _run(args)
    except KeyboardInterrupt:
        print("vsph: interrupted", file=sys.stderr)
        return 130
    except (ValueError, NotImplementedError, FileNotFoundError) as err:
        return _fail(str(err), args.debug)


def _list() -> int:
    from .scenes import PRESETS

    width = max(len(n) for n in PRESETS)
    for name, scene in PRESETS.items():
        print(f"{name:<{width}}  {scene.description}")
    return 0


def _parse_sets(items):
    out = {}
    for item in items:
        if "=" not in item:
            raise ValueError(f"--set {item!r}: expected KEY=VALUE")
        key, value = item.split("=", 1)
        out[key.strip()] = value
    return out


def _run(args) -> int:
    import os
    from pathlib import Path

    overrides = _parse_sets(args.set)
    if args.dx is not None:
        overrides["dx"] = args.dx
    if args.t_end is not None:
        overrides["t_end"] = args.t_end
    if args.frame_interval is not None:
        overrides["frame_interval"] = args.frame_interval

    # validation before any heavy import or work
    from . import io as vio
    from .scenes import apply_overrides, load_toml, preset

    if args.scene.endswith(".toml") or os.path.sep in args.scene:
        scene = load_toml(args.scene)
    else:
        scene = preset(args.scene)
    scene = apply_overrides(scene, overrides)
    out = vio.check_output_dir(args.out or Path("runs") / scene.name)

    import jax

    if args.dtype == "float64":
        jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp

    from .driver import SimulationError, frame_data, simulate
    from .plot import plot_frame
    from .scenes import build

    dtype = jnp.float64 if args.dtype == "float64" else jnp.float32
    setup = build(scene, dtype=dtype, method=args.method)
    print(f"vsph: {scene.name}: {setup.n_fluid} fluid + {setup.n_wall} wall particles, "
          f"method {args.method}, dt <= {setup.dt:.3g} s, to t = {scene.t_end} s -> {out}", file=sys.stderr)
    last = {}

    def on_frame(i, frame):
        vio.write_frame(out, i, frame, vtk=not args.no_vtk)
        last["frame"] = frame

    try:
        result = simulate(setup, method=args.method, neighbor_format=args.neighbor_format,
                          on_frame=on_frame, progress=not args.no_progress)
    except SimulationError as err:
        summary = {"scene": scene.name, "method": args.method, "status": "failed", "reason": err.reason,
                   "step": err.step, "time": err.time, "particle": err.particle}
        if err.last_good_state is not None:
            frame = {k: v for k, v in last.get("frame", {}).items()}
            frame.update(position=err.last_good_state.position, velocity=err.last_good_state.velocity,
                         time=err.last_good_state.time)
            if "kind" in frame:
                vio.write_frame(out, 99999, frame, vtk=False)
        vio.write_summary(out, summary)
        print(f"vsph: run failed: {err}; last good state and summary written to {out}", file=sys.stderr)
        return 3
    summary = dict(result.summary)
    summary["dtype"] = args.dtype
    summary["output"] = str(out)
    vio.write_summary(out, summary)
    plot_frame(last["frame"], Path(out) / "final.png", title=scene.name)
    print(f"vsph: done: {summary['steps']} steps in {summary['wall_time_s']:.1f} s "
          f"(compile {summary['compile_time_s']:.1f} s); outputs in {out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
