"""Command line: ``jslug run``, ``jslug scenes``, ``jslug scene``, ``jslug fit-beta``, ``jslug export``.

Examples::

    jslug run                              # the default scene (horizontal_slug('coarse'))
    jslug run my_scene.toml --out runs/a   # writes runs/a/result.h5 and runs/a/slug.png
    jslug run --t-end 0.005 --out /tmp/x   # a short run
    jslug scenes                           # list presets and variants
    jslug scene horizontal_slug --variant sec4-p1e5 -o sec4.toml   # a preset as TOML, to edit
    jslug fit-beta out/result.h5 --window 0.5 3 --free beta,P       # holdup coefficient of a run
    jslug export out/result.h5 --vtk out/vtk   # out/vtk/result_00000.vtu ... and result.pvd (ParaView)

Every result file has its XDMF file beside it (``out/result.xdmf``), which opens in
ParaView as it is; ``jslug export --xdmf`` rewrites it (e.g. for a file of an older jslug).

Exit codes: 0 run completed; 1 the run stopped (fault printed on stderr) or its
picture could not be made; 2 bad command line or scene file.
"""
from __future__ import annotations

import argparse
import inspect
import os
import sys
import time
import tomllib
from pathlib import Path

import numpy as np

EXIT_OK, EXIT_FAILED, EXIT_BAD_INPUT = 0, 1, 2


def _err(msg):
    print(f"jslug: error: {msg}", file=sys.stderr)


def _first_line(obj) -> str:
    doc = inspect.getdoc(obj) or ""
    return doc.strip().splitlines()[0] if doc.strip() else ""


# ----------------------------------------------------------------------------- run
def _load_scene_file(path):
    """Load a scene file; returns (scene, None) or (None, message)."""
    import jslug
    try:
        return jslug.load_scene(path), None
    except FileNotFoundError:
        return None, f"scene file {str(path)!r} not found"
    except IsADirectoryError:
        return None, f"scene file {str(path)!r} is a directory, not a TOML file"
    except PermissionError:
        return None, f"scene file {str(path)!r} cannot be read (permission denied)"
    except tomllib.TOMLDecodeError as e:
        return None, f"scene file {str(path)!r} is not valid TOML: {e}"
    except UnicodeDecodeError as e:
        return None, f"scene file {str(path)!r} is not valid TOML (not UTF-8 text): {e}"
    except jslug.SceneError as e:
        return None, f"bad scene file {str(path)!r}: {e}"
    except (TypeError, ValueError, KeyError) as e:  # e.g. a block without x0, a bad wall
        return None, f"bad scene file {str(path)!r}: {type(e).__name__}: {e}"


def _fmt(v, unit=""):
    try:
        v = float(v)
    except (TypeError, ValueError):
        return "n/a"
    return "n/a" if v != v else f"{v:.6g}{(' ' + unit) if unit else ''}"


class _BadInput(Exception):
    """A command-line input the run cannot start from (the message says why)."""


def _scene_of(args):
    """(scene, source text) of ``jslug run``'s arguments, validated; raises _BadInput."""
    import jslug
    resume = getattr(args, "resume", None)
    if resume is not None:
        if args.scene is not None:
            raise _BadInput("give either SCENE.toml or --resume RESULT.h5, not both")
        try:
            scene = jslug.load(resume).scene
        except (OSError, KeyError, ValueError) as e:
            raise _BadInput(f"--resume: cannot read {resume!r} as a jslug result: {type(e).__name__}: {e}")
        source = f"the last output of {resume} (resumed)"
    elif args.scene is None:
        scene, source = jslug.scenes.default_scene(), "default scene (jslug.scenes.default_scene())"
    else:
        scene, msg = _load_scene_file(args.scene)
        if scene is None:
            raise _BadInput(msg)
        source = f"scene file {args.scene}"
    if args.t_end is not None:
        scene = scene.replace(t_end=float(args.t_end))
    preset = getattr(args, "solver", None)
    if preset is not None:
        try:
            scene = scene.replace(solver=preset)
        except jslug.SceneError as e:
            raise _BadInput(f"--solver: {e}")
        source += f", solver preset {preset!r}"
    options = _solver_options(getattr(args, "solver_option", None) or [])
    if options:
        try:
            scene = scene.replace(solver=options)
        except jslug.SceneError as e:
            raise _BadInput(f"--solver-option: {e}")
        source += ", solver " + ", ".join(f"{k} = {v!r}" for k, v in options.items())
    where = f" in {args.scene!r}" if args.scene else ""
    try:
        scene.validate()
    except jslug.SceneError as e:
        raise _BadInput(f"invalid scene{where}: {e}")
    except (TypeError, ValueError) as e:
        raise _BadInput(f"invalid scene{where}: {type(e).__name__}: {e}")
    return scene, source


def _solver_options(items) -> dict:
    """``--solver-option KEY=VALUE`` items as a dict; VALUE is read as a TOML value (a number,
    true/false, a quoted string) or else kept as a bare string."""
    import tomllib
    out = {}
    for item in items:
        key, eq, text = item.partition("=")
        key = key.strip()
        key = key[len("solver."):] if key.startswith("solver.") else key  # as the messages name them
        if not eq or not key:
            raise _BadInput(f"--solver-option {item!r}: give KEY=VALUE, for example --solver-option max_cg_iter=4000")
        try:
            out[key] = tomllib.loads(f"v = {text.strip()}")["v"]
        except tomllib.TOMLDecodeError:
            out[key] = text.strip()
    return out


def cmd_run(args) -> int:
    import jslug
    from jslug.plot import pipe_figure, slug_figure

    resume = getattr(args, "resume", None)
    try:
        scene, source = _scene_of(args)
    except _BadInput as e:
        _err(str(e))
        return EXIT_BAD_INPUT

    out = Path(args.out) if resume is None else Path(resume).parent
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        _err(f"cannot create output folder {str(out)!r}: {e}")
        return EXIT_BAD_INPUT
    h5, png = (out / "result.h5", out / "slug.png") if resume is None else (Path(resume), out / "slug.png")
    n0 = len(scene.particles()[0])
    print(f"jslug: running {scene.name!r} from {source}: {n0} particles, t_end = {scene.t_end:g} s, "
          f"dt = {scene.dt:g} s -> {h5}", flush=True)

    t0 = time.perf_counter()
    if resume is None:
        result = jslug.simulate(scene, out=str(h5), progress=not args.no_progress, throw=False)
    else:
        changed = args.solver is not None or bool(args.solver_option)
        result = jslug.resume(str(h5), t_end=args.t_end, solver=scene.solver if changed else None,
                              progress=not args.no_progress, throw=False)
    wall = time.perf_counter() - t0

    code = EXIT_OK if result.status == "completed" else EXIT_FAILED
    try:
        if hasattr(scene.get_conduit(), "centreline"):
            pipe_figure(result, str(png))  # a bent pipe: the layout, zooms on tail and front, monitors
        else:
            slug_figure(result, str(png))
    except Exception as e:  # the run's data are in the h5 file; say why the picture is missing
        _err(f"could not draw {png}: {type(e).__name__}: {e}")
        png = None
        code = EXIT_FAILED

    _report(result, n0, wall, h5, png)
    return code


def _report(result, n0, wall, h5, png):
    """The summary lines of ``jslug run``."""
    from jslug.io import xdmf_path
    from jslug.plot import last_output
    dg = result.diagnostics
    k = last_output(result)
    k = (len(dg["time"]) - 1 if "time" in dg and len(dg["time"]) else None) if k is None else k
    timing = result.timing or {}
    print(f"status:          {result.status}")
    print(f"particles:       {n0}")
    print(f"steps:           {timing.get('steps', 'n/a')}")
    print(f"wall time:       {wall:.1f} s (setup and compile {timing.get('setup_and_compile_s', 0.0):.1f} s, "
          f"first chunk {timing.get('first_chunk_s', 0.0):.1f} s, run {timing.get('run_s', 0.0):.1f} s)")
    if k is not None:
        print(f"final time:      {_fmt(dg['time'][k], 's')}")
        if "front_position" in dg:
            print(f"front position:  {_fmt(dg['front_position'][k], 'm')}")
        if "front_velocity" in dg:
            print(f"front velocity:  {_fmt(dg['front_velocity'][k], 'm/s')}")
    print(f"result:          {h5}")
    if xdmf_path(h5).is_file():
        print(f"for ParaView:    {xdmf_path(h5)}")
    if png is not None:
        print(f"picture:         {png}")
    if result.status != "completed":
        _err(f"run {result.status}: {result.fault or 'no diagnosis'}"
             f" (the last good output is kept in {h5})")


# ----------------------------------------------------------------------------- scenes
def _variant_text(params: dict) -> str:
    units = {"L0": "m", "D": "m", "P": "Pa", "f": "", "d": "m", "dt": "s", "t_end": "s"}
    parts = []
    for key, unit in units.items():
        if key in params:
            parts.append(f"{key} = {params[key]:.4g}{(' ' + unit) if unit else ''}")
    return ", ".join(parts)


def cmd_scenes(args) -> int:
    import jslug
    presets = jslug.scenes.PRESETS
    width = max(len(n) for n in presets)
    print("Preset scenes (jslug scene NAME -o FILE.toml writes one as TOML):")
    for name, fn in presets.items():
        print(f"  {name:<{width}}  {_first_line(fn)}")
    variants = getattr(jslug.scenes, "HORIZONTAL_VARIANTS", {})
    if variants:
        try:
            default_name = jslug.scenes.default_scene().name
        except Exception:  # pragma: no cover - a broken default should not break the listing
            default_name = None
        vw = max(len(v) for v in variants)
        print("\nVariants of horizontal_slug (jslug scene horizontal_slug --variant V):")
        for v, params in variants.items():
            mark = "  [default scene of `jslug run`]" if default_name == f"horizontal_slug[{v}]" else ""
            print(f"  {v:<{vw}}  {_variant_text(params)}{mark}")
    sp = jslug.SOLVER_PRESETS
    pw = max(len(n) for n in sp)
    print("\nSolver presets (jslug run --solver NAME, or solver = \"NAME\" in a scene file):")
    for name, spec in sp.items():
        kv = ", ".join(f"{k} = {v:g}" for k, v in spec["fields"].items())
        print(f"  {name:<{pw}}  {spec['summary']} ({kv})")
    return EXIT_OK


def cmd_scene(args) -> int:
    import jslug
    presets = jslug.scenes.PRESETS
    if args.name not in presets:
        _err(f"unknown preset {args.name!r}; known presets: {', '.join(presets)}")
        return EXIT_BAD_INPUT
    fn = presets[args.name]
    kw = {}
    if args.variant is not None:
        if "variant" not in inspect.signature(fn).parameters:
            _err(f"preset {args.name!r} has no variants (--variant is for horizontal_slug)")
            return EXIT_BAD_INPUT
        kw["variant"] = args.variant
    try:
        scene = fn(**kw)
        text = scene.to_toml()
    except (ValueError, TypeError) as e:
        _err(str(e))
        return EXIT_BAD_INPUT
    header = f"# jslug scene: {args.name}" + (f" --variant {args.variant}" if args.variant else "") \
        + "\n# Edit the values below and run with: jslug run THIS_FILE.toml\n"
    if args.output in (None, "-"):
        sys.stdout.write(header + text)
        return EXIT_OK
    try:
        parent = os.path.dirname(os.path.abspath(args.output))
        os.makedirs(parent, exist_ok=True)
        with open(args.output, "w") as fh:
            fh.write(header + text)
    except OSError as e:
        _err(f"cannot write {args.output!r}: {e}")
        return EXIT_BAD_INPUT
    print(f"wrote {args.output}")
    return EXIT_OK


# ----------------------------------------------------------------------------- fit-beta


def _load_result_file(path: Path):
    """(Result, None), or (None, a message saying what the file is not: jslug.io.check_result_file)."""
    import jslug
    from jslug import io
    try:
        io.check_result_file(path)
        return jslug.load(path), None
    except (FileNotFoundError, IsADirectoryError, ValueError) as e:
        return None, str(e)
    except Exception as e:  # unreadable, damaged or partial
        return None, f"cannot read {str(path)!r} as a jslug result: {type(e).__name__}: {e}"


def cmd_fit_beta(args) -> int:
    from jslug import holdup
    from jslug.plot import holdup_figure

    path = Path(args.result)
    result, msg = _load_result_file(path)
    if result is None:
        _err(msg)
        return EXIT_BAD_INPUT
    n_out = len(result.diagnostics.get("time", ()))
    if n_out < 3:
        t_last = f", t = {float(result.diagnostics['time'][-1]):.6g} s last" if n_out else ""
        _err(f"{path} holds {n_out} output{'s' if n_out != 1 else ''}{t_last} (status {result.status!r}): "
             f"fit-beta needs a front history of at least 3 outputs; run the scene longer (--t-end) or with "
             f"a shorter output_interval")
        return EXIT_BAD_INPUT
    free = tuple(n.strip() for n in args.free.split(",") if n.strip())
    window = tuple(args.window) if args.window else None
    try:
        fit = holdup.fit_beta(result, window=window, free=free, beta0=args.beta0)
        prm = holdup.model_parameters(result)
        h = holdup.front_history(result)
        sel = holdup.window_mask(h["x"], window)
        try:
            length = holdup.beta_from_length(result, window=window)
        except holdup.HoldupError:
            length = None
        try:
            tail = holdup.beta_from_tail(result)
        except holdup.HoldupError:
            tail = None
    except holdup.HoldupError as e:
        _err(str(e))
        return EXIT_BAD_INPUT
    print(f"{path}: scene {result.scene.name!r}, {int(sel.sum())} samples over a travel of "
          f"{h['x'][sel].min():.4g} to {h['x'][sel].max():.4g} m")
    print(f"beta = {fit.beta:.5f} +- {fit.beta_stderr:.5f}   (fit of the corrected (B2) to u({fit.against}); "
          f"free: {', '.join(fit.free)})")
    if "P" in fit.free:
        print(f"P    = {fit.P:.6g} +- {fit.P_stderr:.3g} Pa (scene: {prm['P']:.6g} Pa)")
    if "f" in fit.free:
        print(f"f    = {fit.f:.5g} +- {fit.f_stderr:.2g} (scene: {prm['f']:.5g})")
    print(f"residual {fit.residual_rms:.4g} m/s RMS, velocity noise {fit.noise_rms:.3g} m/s, "
          f"{fit.iterations} iterations, {'converged' if fit.converged else 'NOT converged'}")
    if length is not None:
        print(f"beta from the inner-length slope (Eq. 13): {length.beta:.5f} +- {length.stderr:.5f}")
    if tail is not None and np.isfinite(tail.beta).any():
        print(f"beta from the tail depth (Sec. 4.3), last output: {tail.beta[np.isfinite(tail.beta)][-1]:.5f}")
    out = Path(args.plot) if args.plot else path.with_name(path.stem + "_holdup.png")
    try:
        holdup_figure(out, x=h["x"], u=h["u"], params=prm, fit=fit, inner_length=h["inner_length"],
                      length_estimate=length, tail_estimate=tail, title=f"{result.scene.name}: holdup")
    except OSError as e:
        _err(f"cannot write the picture {str(out)!r}: {e}")
        return EXIT_FAILED
    print(f"wrote {out}")
    return EXIT_OK if fit.converged else EXIT_FAILED


# ----------------------------------------------------------------------------- export
def cmd_export(args) -> int:
    import xml.etree.ElementTree as ET

    from jslug import io

    path = Path(args.result)
    if args.vtk is None and not args.xdmf:
        _err("nothing to export: give --vtk DIR (VTU files and a .pvd) and/or --xdmf")
        return EXIT_BAD_INPUT
    try:
        if args.xdmf:
            print(f"wrote {io.write_xdmf(path)}")
        if args.vtk is not None:
            pvd = io.export_vtk(path, args.vtk)
            n = len(ET.parse(pvd).getroot().findall("./Collection/DataSet"))
            print(f"wrote {n} VTU file{'s' if n != 1 else ''} and {pvd}")
    except (FileNotFoundError, IsADirectoryError, ValueError) as e:
        _err(str(e))
        return EXIT_BAD_INPUT
    except (OSError, KeyError) as e:  # an unwritable folder, a foreign HDF5 file
        _err(f"cannot export {str(path)!r}: {type(e).__name__}: {e}")
        return EXIT_BAD_INPUT
    return EXIT_OK


# ----------------------------------------------------------------------------- main
def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="jslug", description="Liquid slugs in pipes by incompressible SPH (JAX).",
                                 epilog="Exit codes: 0 completed, 1 run stopped, 2 bad input.")
    from jslug import __version__
    ap.add_argument("--version", action="version", version=f"jslug {__version__}")
    sub = ap.add_subparsers(dest="command", metavar="COMMAND")

    r = sub.add_parser("run", help="run a scene, write DIR/result.h5 and DIR/slug.png",
                       description="Run a scene (default: jslug.scenes.default_scene()); stream the result "
                                   "to DIR/result.h5 and draw DIR/slug.png.")
    r.add_argument("scene", nargs="?", metavar="SCENE.toml", help="scene file (default: the built-in default scene)")
    r.add_argument("--out", default="out", metavar="DIR", help="output folder (default: out)")
    r.add_argument("--t-end", type=float, default=None, metavar="T", help="end time in s (default: the scene's)")
    r.add_argument("--no-progress", action="store_true", help="no progress bar")
    r.add_argument("--resume", default=None, metavar="RESULT.h5",
                   help="continue a stopped or interrupted run from the last output in its file; "
                        "outputs are appended to it, the picture goes next to it")
    r.add_argument("--solver", default=None, metavar="PRESET",
                   help="solver preset set over the scene's solver settings: fast, balanced or accurate "
                        "(see `jslug scenes`); with --resume it applies from the resumed output on")
    r.add_argument("--solver-option", action="append", default=None, metavar="KEY=VALUE",
                   help="set one solver field (repeatable), for example max_cg_iter=4000; with --resume "
                        "it applies from the resumed output on and is recorded in the file")
    r.set_defaults(func=cmd_run)

    s = sub.add_parser("scenes", help="list preset scenes and variants")
    s.set_defaults(func=cmd_scenes)

    w = sub.add_parser("scene", help="write a preset scene as TOML",
                       description="Write a preset scene as TOML, to edit and run with `jslug run FILE`.")
    w.add_argument("name", metavar="NAME", help="preset name (see `jslug scenes`)")
    w.add_argument("--variant", default=None, metavar="V", help="variant (horizontal_slug only)")
    w.add_argument("-o", "--output", default=None, metavar="FILE.toml", help="output file (default: stdout)")
    w.set_defaults(func=cmd_scene)

    fb = sub.add_parser("fit-beta", help="fit the holdup coefficient beta to a result's front history",
                        description="Fit the 1D model's holdup coefficient beta (corrected B2) to the front "
                                    "velocity of a result, print it with its standard error and the Eq. (13) "
                                    "and tail-depth estimates, and draw RESULT_holdup.png.")
    fb.add_argument("result", metavar="RESULT.h5", help="a result written by `jslug run` or Result.save")
    fb.add_argument("--window", nargs=2, type=float, metavar=("X_MIN", "X_MAX"), default=None,
                    help="travel range of the fit, m (default: all outputs)")
    fb.add_argument("--free", default="beta", metavar="NAMES",
                    help="parameters to fit, comma-separated: beta, and optionally P and/or f (default: beta)")
    fb.add_argument("--beta0", type=float, default=0.05, help="starting guess (default 0.05)")
    fb.add_argument("--plot", default=None, metavar="FILE.png", help="picture path (default: RESULT_holdup.png)")
    fb.set_defaults(func=cmd_fit_beta)

    ex = sub.add_parser("export", help="write a result's particle snapshots as VTU files and a .pvd (ParaView)",
                        description="Write the particle snapshots of a result as one VTU file per output "
                                    "(points with velocity, pressure and the flags surface, upstream, active, "
                                    "parked) and a .pvd collection with the output times, for ParaView. "
                                    "RESULT.xdmf, beside every result file, opens in ParaView without this.")
    ex.add_argument("result", metavar="RESULT.h5", help="a result written by `jslug run` or Result.save")
    ex.add_argument("--vtk", default=None, metavar="DIR",
                    help="folder for RESULT_00000.vtu, ... and RESULT.pvd (made if missing)")
    ex.add_argument("--xdmf", action="store_true", help="(re)write RESULT.xdmf beside the result file")
    ex.set_defaults(func=cmd_export)
    return ap


def main(argv=None) -> int:
    ap = build_parser()
    try:
        args = ap.parse_args(argv)
    except SystemExit as e:  # argparse exits 2 on a bad command line, 0 on --help
        return int(e.code) if isinstance(e.code, int) else EXIT_BAD_INPUT
    if not getattr(args, "command", None):
        ap.print_help()
        return EXIT_BAD_INPUT
    try:
        return args.func(args)
    except BrokenPipeError:  # output piped into e.g. `head`: stop quietly, as Unix tools do
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
