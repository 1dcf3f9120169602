"""The ``vsph`` command.

``vsph list`` names the scenes; ``vsph run SCENE`` runs one (SCENE is a preset name
or a TOML file) and writes frames (.npz and .vtu), ``summary.json`` and a PNG of the
final state. Heavy imports (jax, jax-md) happen only inside the commands, so
``vsph --help`` answers at once. Bad input prints one line naming the field and
value and exits with status 2 (``--debug`` shows the traceback); a run that fails
writes its last good state (``frames/last_good.npz`` and ``last_good_checkpoint.npz``)
and the reason to ``summary.json`` (``status = "failed"``) and exits with 3.

``--checkpoint-every N`` writes ``checkpoint.npz`` in the output folder every N chunks
(a chunk is ``summary["chunk_steps"]`` steps, at most 400, a whole fraction of a frame
interval); ``vsph run --resume DIR`` continues from it with the checkpoint's scene and
options, and refuses a SCENE or option that differs from the checkpoint's.
"""
from __future__ import annotations

import argparse
import math
import sys

SCENE_LINES = None  # filled lazily from vsph_jax.scenes


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="vsph", description="Differentiable variational SPH (Kulasegaram & Bonet).")
    p.add_argument("--debug", action="store_true", help="show tracebacks on errors")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    listing = sub.add_parser("list", help="list the scenes")
    run = sub.add_parser("run", help="run a scene")
    for command in (listing, run):  # `vsph run ... --debug` too; SUPPRESS: an absent flag leaves `vsph --debug` alone
        command.add_argument("--debug", action="store_true", default=argparse.SUPPRESS, help="show tracebacks on errors")
    run.add_argument("scene", nargs="?", default=None,
                     help="a preset name (see 'vsph list') or a scene .toml file (optional with --resume)")
    run.add_argument("--method", default=None, choices=["wcsph", "isph"],
                     help="wcsph (default): explicit weakly compressible (eq. 10); isph: the projection")
    run.add_argument("--dx", type=float, help="particle spacing (m)")
    run.add_argument("--t-end", type=float, help="end time (s)")
    run.add_argument("--out", default=None, help="output folder (default runs/SCENE: the preset's name, a .toml file's "
                                                 "own name; or the --resume folder); a new run there replaces the "
                                                 "frames, summary and PNG an earlier run left (not other files)")
    run.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                     help="override a scene field, e.g. --set viscosity=0.02 (repeatable)")
    run.add_argument("--dtype", default=None, choices=["float32", "float64"], help="default float32")
    run.add_argument("--frame-interval", type=float, help="time between frames (s)")
    run.add_argument("--neighbor-format", default=None, choices=["dense", "sparse"],
                     help="jax-md neighbour-list format (default: dense, measured faster for both methods)")
    run.add_argument("--no-vtk", action="store_true", help="write .npz frames only")
    run.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    run.add_argument("--checkpoint-every", type=int, default=None, metavar="N",
                     help="write OUT/checkpoint.npz every N chunks (a chunk is at most 400 steps)")
    run.add_argument("--resume", default=None, metavar="DIR",
                     help="continue the run whose checkpoint.npz is in DIR (same outputs as an uninterrupted run)")
    run.add_argument("--density-tolerance", type=float, default=None, metavar="X",
                     help="fail when the fluid's max rho/rho0 - 1 exceeds X (default 0.15 wcsph, 0.05 isph)")
    run.add_argument("--energy-tolerance", type=float, default=None, metavar="X",
                     help="fail when the total energy exceeds the first step's E0 by X |E0| (off by default; for "
                          "closed scenes: the dam break, Taylor-Green)")
    run.add_argument("--adaptive", action="store_const", const=True, default=None,
                     help="on a fault, redo the chunk with dt halved (up to 4 times); meant for --method isph")
    run.add_argument("--cfl", type=float, default=None, metavar="C",
                     help="speed-adaptive dt: each chunk at the largest step dt / m (dt: --set dt, else the frame "
                          "interval; m an integer) with max|v| dt / m <= C h, from the last chunk's speed, and within "
                          "the viscous and body-force limits; meant for --method isph (with --adaptive)")
    run.add_argument("--compilation-cache", default=None, metavar="DIR",
                     help="JAX's persistent compilation cache: a second run of the same scene and sizes loads its "
                          "compiled steps instead of compiling them (default $VSPH_COMPILATION_CACHE, else "
                          "~/.cache/vsph_jax/xla; 'off' disables it)")
    return p


def _compilation_cache(jax, choice) -> str | None:
    """Point JAX's persistent compilation cache at ``choice`` (``--compilation-cache``; it wins over everything),
    else the environment's ``VSPH_COMPILATION_CACHE``, else a directory JAX was already given
    (``JAX_COMPILATION_CACHE_DIR``), else ``~/.cache/vsph_jax/xla``; ``off`` (or an empty value) disables it.
    A folder that cannot be created is an error when it was asked for, a warning for the default (the run goes
    on without a cache: a read-only home must not stop a run that never asked for one). Returns the folder."""
    import os
    from pathlib import Path

    explicit = choice is not None
    if choice is None:
        choice = os.environ.get("VSPH_COMPILATION_CACHE")
        explicit = choice is not None
    if choice is not None and choice.strip().lower() in ("off", "0", "none", ""):
        return None
    if choice is None and jax.config.jax_compilation_cache_dir:
        return jax.config.jax_compilation_cache_dir
    path = Path(choice).expanduser() if choice else Path.home() / ".cache" / "vsph_jax" / "xla"
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        if explicit:
            raise ValueError(f"--compilation-cache={str(path)!r} cannot be created ({err.strerror}); "
                             f"give a writable folder or 'off'") from None
        print(f"vsph: warning: no compilation cache ({path}: {err.strerror})", file=sys.stderr)
        return None
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)  # the steps, not every small function
    return str(path)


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
    from .hostmemory import keep_freed_memory

    keep_freed_memory()  # XLA's freed host buffers kept for reuse (vsph_jax.hostmemory): before any computation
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


def _check_options(args) -> None:
    """Options that are not scene fields; one-line errors before any heavy import."""
    if args.checkpoint_every is not None and args.checkpoint_every < 1:
        raise ValueError(f"--checkpoint-every={args.checkpoint_every} is invalid; expected an integer >= 1 (chunks)")
    tol = args.density_tolerance
    if tol is not None and (math.isnan(tol) or not tol > 0):
        raise ValueError(f"--density-tolerance={tol} is invalid; expected a number > 0 (inf: off)")
    tol = args.energy_tolerance
    if tol is not None and (math.isnan(tol) or not tol > 0):
        raise ValueError(f"--energy-tolerance={tol} is invalid; expected a number > 0")
    if args.cfl is not None and not (math.isfinite(args.cfl) and args.cfl > 0):
        raise ValueError(f"--cfl={args.cfl} is invalid; expected a number > 0")
    if args.scene is None and args.resume is None:
        raise ValueError("run: a SCENE (preset name or .toml file) is required unless --resume DIR is given")


def _requested_scene(args):
    """The scene the command line asks for, or ``None`` (resume with nothing to compare)."""
    import os

    from .scenes import apply_overrides, load_toml, parse_overrides, preset

    overrides = parse_overrides(args.set)
    for key, value in (("dx", args.dx), ("t_end", args.t_end), ("frame_interval", args.frame_interval)):
        if value is not None:
            overrides[key] = value
    if args.scene is None:
        return None, overrides
    if args.scene.endswith(".toml") or os.path.sep in args.scene:
        scene = load_toml(args.scene)
    else:
        scene = preset(args.scene)
    return apply_overrides(scene, overrides), overrides


def _run(args) -> int:
    import logging
    from pathlib import Path

    _check_options(args)
    # validation before any heavy import or work
    from . import io as vio
    from .checkpoint import CHECKPOINT_NAME, CheckpointError, load_checkpoint, save_checkpoint
    from .scenes import apply_overrides, scene_from_dict, scene_to_dict

    scene, overrides = _requested_scene(args)
    ckpt = None
    options = {"method": args.method, "dtype": args.dtype, "neighbor_format": args.neighbor_format,
               "density_tolerance": args.density_tolerance, "adaptive": args.adaptive,
               "energy_tolerance": args.energy_tolerance, "cfl": args.cfl}
    defaults = {"method": "wcsph", "dtype": "float32", "neighbor_format": None, "density_tolerance": None,
                "adaptive": False, "energy_tolerance": None, "cfl": None}
    checkpoint_every = args.checkpoint_every
    if args.resume is not None:
        ckpt = load_checkpoint(args.resume)
        where = f"checkpoint in {args.resume!r}"
        saved = scene_from_dict(ckpt.config["scene"], source=where)
        if scene is None:
            scene = apply_overrides(saved, overrides)
        try:
            if scene_to_dict(scene) != scene_to_dict(saved):
                ckpt.check_matches(dict(ckpt.config, scene=scene_to_dict(scene)), source=where)
            for key in options:
                saved_value = ckpt.config.get(key)
                if options[key] is None:
                    options[key] = saved_value
                elif options[key] != saved_value:
                    raise CheckpointError(f"{where} is for another run: {key}={saved_value!r} there, "
                                          f"{key}={options[key]!r} here")
        except CheckpointError as err:
            raise ValueError(f"{err}; refusing to resume") from None
        if checkpoint_every is None:
            checkpoint_every = ckpt.progress.get("checkpoint_every")
    options = {k: defaults[k] if v is None else v for k, v in options.items()}
    out = vio.check_output_dir(args.out or args.resume or Path("runs") / scene.name)

    import jax

    _compilation_cache(jax, args.compilation_cache)
    if options["dtype"] == "float64":
        jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp

    from .driver import SimulationError, simulate
    from .plot import plot_frame
    from .scenes import build

    logger = logging.getLogger("vsph_jax")
    if not logger.handlers:
        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(logging.Formatter("vsph: warning: %(message)s"))
        logger.addHandler(handler)
        logger.propagate = False

    method = options["method"]
    dtype = jnp.float64 if options["dtype"] == "float64" else jnp.float32
    setup = build(scene, dtype=dtype, method=method)
    if options["cfl"] is not None and scene.dt is None:  # the speed picks dt / m below this ceiling
        import dataclasses

        setup = dataclasses.replace(setup, dt=min(scene.frame_interval or scene.t_end, scene.t_end))
    start = "" if ckpt is None else f", resuming from step {int(ckpt.state['step'])}, t = {float(ckpt.state['time']):.6g} s"
    print(f"vsph: {scene.name}: {setup.n_fluid} fluid + {setup.n_wall} wall particles, "
          f"method {method}, dt <= {setup.dt:.3g} s, to t = {scene.t_end} s -> {out}{start}", file=sys.stderr)
    if ckpt is None:  # a new run, its input checked (build): an earlier run's later frames, PNG, summary would be stale
        vio.remove_run_outputs(out)
    last = {}

    def on_frame(i, frame):
        vio.write_frame(out, i, frame, vtk=not args.no_vtk)
        last["frame"] = frame

    def on_checkpoint(checkpoint):
        save_checkpoint(Path(out) / CHECKPOINT_NAME, checkpoint)

    try:
        result = simulate(setup, method=method, neighbor_format=options["neighbor_format"], on_frame=on_frame,
                          progress=not args.no_progress, density_tolerance=options["density_tolerance"],
                          adaptive=options["adaptive"], checkpoint_every=checkpoint_every,
                          energy_tolerance=options["energy_tolerance"], cfl=options["cfl"],
                          on_checkpoint=on_checkpoint, resume=ckpt)
    except CheckpointError as err:
        raise ValueError(f"{err}; refusing to resume") from None
    except SimulationError as err:
        summary = dict(err.summary or {"scene": scene.name, "method": method})
        summary.update(status="failed", reason=err.reason, step=err.step, time=err.time, particle=err.particle,
                       value=err.value, dtype=options["dtype"], output=str(out))
        if err.last_good_frame is not None:
            vio.write_frame(out, "last_good", err.last_good_frame, vtk=False)
            summary["last_good"] = {"frame": "frames/last_good.npz", "time": float(err.last_good_frame["time"])}
        if err.checkpoint is not None:
            save_checkpoint(Path(out) / "last_good_checkpoint.npz", err.checkpoint)
            summary.setdefault("last_good", {})["checkpoint"] = "last_good_checkpoint.npz"
        vio.write_summary(out, summary)
        print(f"vsph: run failed: {err}; last good state and summary written to {out}", file=sys.stderr)
        if method == "isph" and scene.projection == "central":
            print("vsph: hint: the paper's velocity-level form (projection = \"central\", the default) is the least "
                  "robust of the projection's forms (it stops at the dam break's far-wall impact and loses the "
                  "Taylor-Green vortex within 0.1 s); the validation runs use the standard form, --set "
                  "projection=standard, with --adaptive (README, \"The projection\", \"Validation\")", file=sys.stderr)
        return 3
    summary = dict(result.summary)
    summary["dtype"] = options["dtype"]
    summary["output"] = str(out)
    vio.write_summary(out, summary)
    if "frame" in last:
        plot_frame(last["frame"], Path(out) / "final.png", title=scene.name)
    print(f"vsph: done: {summary['steps']} steps in {summary['wall_time_s']:.1f} s "
          f"(compile {summary['compile_time_s']:.1f} s); outputs in {out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
