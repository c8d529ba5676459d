"""The `ctr-jax` command line (typer): solve one equilibrium, sweep joints and loads, plot, demo.

    ctr-jax solve huang2017 --rotation-deg -30,30 --tip-force 0,5,0 --json
    ctr-jax sweep huang2017 --grid "rotation_deg[1]=-180:180:73" --out results.nc
    ctr-jax plot results.nc --color tube_twist_deg[1] --out workspace.png
    ctr-jax demo --out demo/
    ctr-jax design task.toml --out designed/

The process runs JAX in float64 (`jax_enable_x64`). Inputs and JSON outputs are in SI units (m, rad, N,
N m); the human-readable output shows mm and degrees. Bad input ends with a one-line `Error: ...` on
stderr and exit code 1 (2 for command-line usage errors); an equilibrium that did not converge gives
exit code 3 after its output.

One module for every command: they share the typer app, the robot/joints/loads setup, the input
parsers and the error boundary (`_cli_errors`), and each command is a short section on top of them.
"""

from __future__ import annotations

import datetime
import functools
import json
import math
import os
import re
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Annotated, Any

import typer

__all__ = ["app", "main"]

EXIT_ERROR = 1
EXIT_NOT_CONVERGED = 3
EXIT_UNSTABLE = 4
_DEFAULT_CHUNK = 256

app = typer.Typer(
    name="ctr-jax",
    help=(
        "Equilibria of concentric-tube robots under loads (ctr_jax). ROBOT is a TOML robot file or a preset "
        "name (see `ctr-jax presets`). SI units on input and in JSON/netCDF output (m, rad, N, N m); the "
        "tables show mm and degrees. This command runs JAX in float64 (jax_enable_x64)."
    ),
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    rich_markup_mode=None,
)


def _version(value: bool) -> None:
    if value:
        from importlib.metadata import version

        typer.echo(f"ctr_jax {version('ctr_jax')}")
        raise typer.Exit()


@app.callback()
def _main(
    version: Annotated[bool, typer.Option("--version", callback=_version, is_eager=True,
                                          help="Print the version and exit.")] = False,
) -> None:
    """Equilibria of concentric-tube robots under loads; float64 throughout (jax_enable_x64)."""
    _enable_float64()


def main() -> None:
    """Entry point of the `ctr-jax` script: JAX's persistent compilation cache on (see
    `_enable_compilation_cache`), then the command."""
    _enable_compilation_cache()
    app()


_CACHE_OFF = ("", "0", "off", "none", "false", "no")


def default_cache_dir() -> Path:
    """The CLI's compilation cache folder: `$CTR_JAX_CACHE_DIR` if set, else `ctr_jax/jax` under the user's
    cache directory (`$XDG_CACHE_HOME`, else `~/.cache`; `%LOCALAPPDATA%` on Windows, `~/Library/Caches`
    on macOS)."""
    setting = os.environ.get("CTR_JAX_CACHE_DIR")
    if setting is not None and setting.strip().lower() not in _CACHE_OFF:
        return Path(setting).expanduser()
    if os.environ.get("XDG_CACHE_HOME"):
        base = Path(os.environ["XDG_CACHE_HOME"])
    elif sys.platform == "win32" and os.environ.get("LOCALAPPDATA"):
        base = Path(os.environ["LOCALAPPDATA"])
    elif sys.platform == "darwin":
        base = Path.home() / "Library" / "Caches"
    else:
        base = Path.home() / ".cache"
    return base / "ctr_jax" / "jax"


def _enable_compilation_cache() -> Path | None:
    """Turn on JAX's persistent compilation cache for this process, in `default_cache_dir()`, so that a
    repeated command loads its compiled programs instead of compiling them again.

    `CTR_JAX_CACHE_DIR=off` (or 0, none, empty) turns it off; a `JAX_COMPILATION_CACHE_DIR` set by the user
    wins. The command line checks every input eagerly before it solves, so it also switches equinox's
    traced checks (`eqx.error_if`) to their NaN mode unless `EQX_ON_ERROR` is set: their host callbacks
    would otherwise keep the solver's program out of the persistent cache. Returns the folder, or None.
    """
    setting = os.environ.get("CTR_JAX_CACHE_DIR")
    if setting is not None and setting.strip().lower() in _CACHE_OFF:
        return None
    import jax

    configured = jax.config.jax_compilation_cache_dir
    folder = Path(configured) if configured else default_cache_dir()
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None  # a read-only home: run without the cache
    if not configured:
        jax.config.update("jax_compilation_cache_dir", str(folder))
    # cache every program: the small eager ones of reading a robot file add up to a noticeable start-up
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    if "EQX_ON_ERROR" not in os.environ:
        try:
            import equinox._errors as equinox_errors
        except ImportError:  # pragma: no cover - another equinox layout: keep its checks, lose the cache
            pass
        else:
            if getattr(equinox_errors, "EQX_ON_ERROR", None) == "raise":
                equinox_errors.EQX_ON_ERROR = "nan"
    return folder


def _enable_float64() -> None:
    import jax

    jax.config.update("jax_enable_x64", True)


# ------------------------------------------------------------------------------------- error boundary

class CLIError(Exception):
    """A user error with a one-line message (becomes `Error: <message>`, exit code 1)."""


def _one_line(error: BaseException) -> str:
    text = str(error)
    match = re.search(r"EquinoxRuntimeError: (.+)", text)
    if match:
        return match.group(1).strip()
    lines = [line.strip() for line in text.splitlines() if line.strip()]
    if isinstance(error, KeyError) and lines:
        return lines[0].strip("'\"")
    return lines[0] if lines else type(error).__name__


def _cli_errors(command: Callable) -> Callable:
    """Turn user errors raised by a command into `Error: <one line>` on stderr and exit code 1.

    Set CTR_JAX_DEBUG=1 to get the traceback instead.
    """

    @functools.wraps(command)
    def wrapper(*args, **kwargs):
        try:
            return command(*args, **kwargs)
        except (typer.Exit, typer.Abort, KeyboardInterrupt):
            raise
        except Exception as error:  # the CLI boundary: no tracebacks for users
            if os.environ.get("CTR_JAX_DEBUG"):
                raise
            known = (CLIError, ValueError, TypeError, OSError, KeyError, IndexError, RuntimeError)
            prefix = "" if isinstance(error, known) else f"internal error ({type(error).__name__}): "
            hint = "" if isinstance(error, known) else " (set CTR_JAX_DEBUG=1 for the traceback)"
            typer.echo(f"Error: {prefix}{_one_line(error)}{hint}", err=True)
            raise typer.Exit(EXIT_ERROR) from None

    return wrapper


# ----------------------------------------------------------------------------------- parsing inputs

def _numbers(text: str, option: str, count: int | None = None, what: str = "") -> list[float]:
    """Comma-separated finite numbers, e.g. `0,5,0`; `count` of them when given."""
    parts = [p.strip() for p in text.replace(";", ",").split(",")]
    try:
        values = [float(p) for p in parts]
    except ValueError:
        raise CLIError(f"{option}: expected comma-separated numbers{what}, got {text!r}") from None
    if count is not None and len(values) != count:
        raise CLIError(f"{option}: expected {count} comma-separated numbers{what}, got {len(values)} "
                       f"({text!r})")
    if not all(math.isfinite(v) for v in values):
        raise CLIError(f"{option}: numbers must be finite, got {text!r}")
    return values


class _Setup:
    """Robot, joints, loads and solver assembled from the common options of `solve` and `sweep`."""

    def __init__(self, robot_source, joint_set, translation, rotation_deg, load_set, tip_force, tip_moment,
                 gravity, num_steps, *, check_joints=True):
        import jax.numpy as jnp

        import ctr_jax._io._robot_file as files
        from ctr_jax._joints import Joints
        from ctr_jax._loads import STANDARD_GRAVITY, Loads, gravity_force
        from ctr_jax._shooting._settings import ShootingSolver

        self.file = files.load_robot_file(robot_source)
        robot = self.file.robot
        n = robot.num_tubes
        per_tube = f" (one per tube, outermost first: {', '.join(self.file.tube_names)})"
        if joint_set is None:
            joints = self.file.default_joints()
            self.joint_set = next(iter(self.file.joints), None)
        else:
            if joint_set not in self.file.joints:
                raise CLIError(f"--joints: no joint set {joint_set!r} in {self.file.source} "
                               f"(joint sets: {', '.join(self.file.joints) or 'none'})")
            joints, self.joint_set = self.file.joints[joint_set], joint_set
        beta = jnp.asarray(_numbers(translation, "--translation", n, per_tube) if translation is not None
                           else joints.translation, float)
        alpha = (jnp.deg2rad(jnp.asarray(_numbers(rotation_deg, "--rotation-deg", n, per_tube), float))
                 if rotation_deg is not None else jnp.asarray(joints.rotation, float))
        self.joints = Joints(translation=beta, rotation=alpha)
        self.joint_options = translation is not None or rotation_deg is not None

        if load_set is None:
            loads, self.load_set = Loads(), None
        else:
            if load_set not in self.file.loads:
                raise CLIError(f"--loads: no load set {load_set!r} in {self.file.source} "
                               f"(load sets: {', '.join(self.file.loads) or 'none'})")
            loads, self.load_set = self.file.loads[load_set], load_set
        changes: dict[str, Any] = {}
        if tip_force is not None:
            changes["tip_force"] = jnp.asarray(_numbers(tip_force, "--tip-force", 3, " FX,FY,FZ in N"), float)
        if tip_moment is not None:
            changes["tip_moment"] = jnp.asarray(_numbers(tip_moment, "--tip-moment", 3, " MX,MY,MZ in N m"),
                                                float)
        # gravity: the flag and a load set with `gravity` apply it once (an error if they disagree)
        flag_gravity = (0.0, 0.0, -STANDARD_GRAVITY) if gravity else None
        set_gravity = self.file.load_gravity.get(load_set) if load_set is not None else None
        self.gravity, self.gravity_source = set_gravity, f"load set {load_set!r}" if set_gravity else None
        if flag_gravity is not None and set_gravity is not None:
            if not all(math.isclose(a, b, rel_tol=1e-9, abs_tol=1e-12) for a, b in zip(flag_gravity,
                                                                                      set_gravity)):
                raise CLIError(f"--gravity: the load set {load_set!r} already applies gravity "
                               f"{_vector(set_gravity)} m/s^2, --gravity would apply {_vector(flag_gravity)} "
                               "m/s^2: drop one of them")
            self.gravity_source = f"load set {load_set!r} and --gravity (applied once)"
        elif flag_gravity is not None:
            try:
                weight = gravity_force(robot)
            except ValueError as error:
                raise CLIError(f"--gravity: {error}") from None
            if loads.tube_distributed_force is not None:  # the set's own per-tube forces, plus the weight
                weight = weight + loads.tube_distributed_force
            changes["tube_distributed_force"] = weight
            self.gravity, self.gravity_source = flag_gravity, "--gravity"
        self.loads = _replace_loads(loads, **changes)
        if num_steps < 1:
            raise CLIError(f"--num-steps: must be >= 1, got {num_steps}")
        self.solver = ShootingSolver(num_steps=num_steps)
        if check_joints:  # a sweep checks every grid point instead
            files.check_configuration(robot, self.joints, self.loads, "joints and loads")

    @property
    def robot(self):
        return self.file.robot


def _vector(values, digits: int = 6) -> str:
    """`(a, b, c)` with `digits` significant digits (a value that rounds to zero prints unsigned)."""
    return "(" + ", ".join(f"{v:z.{digits}g}" for v in values) + ")"


def _replace_loads(loads, **changes):
    """A copy of `loads` with some fields replaced (arrays, float)."""
    from ctr_jax._loads import Loads

    fields = dict(tip_force=loads.tip_force, tip_moment=loads.tip_moment,
                  point_force_positions=loads.point_force_positions, point_forces=loads.point_forces,
                  distributed_force=loads.distributed_force, distributed_moment=loads.distributed_moment,
                  tube_distributed_force=loads.tube_distributed_force)
    fields.update(changes)
    return Loads(**fields)


RobotArg = Annotated[str, typer.Argument(help="Robot file (TOML) or preset name (see `ctr-jax presets`).",
                                         show_default=False)]
JointsOpt = Annotated[str | None, typer.Option(
    "--joints", "-j", help="Named joint set of the robot file (default: its first one, else all zero).")]
TranslationOpt = Annotated[str | None, typer.Option(
    "--translation", help="Base translations beta_i in m, comma-separated, outermost tube first, each <= 0 "
    "(overrides the joint set's).")]
RotationOpt = Annotated[str | None, typer.Option(
    "--rotation-deg", help="Base rotations alpha_i in degrees, comma-separated, outermost tube first "
    "(overrides the joint set's).")]
LoadsOpt = Annotated[str | None, typer.Option(
    "--loads", "-l", help="Named load set of the robot file (default: no loads).")]
TipForceOpt = Annotated[str | None, typer.Option(
    "--tip-force", help="Tip force FX,FY,FZ in N, world frame (overrides the load set's).")]
TipMomentOpt = Annotated[str | None, typer.Option(
    "--tip-moment", help="Tip moment MX,MY,MZ in N m, world frame (overrides the load set's).")]
GravityOpt = Annotated[bool, typer.Option(
    "--gravity", help="Add the tubes' weight, standard gravity along -z (base pointing up); needs the "
    "tubes' densities. With a load set that already has gravity it is applied once.")]
StepsOpt = Annotated[int, typer.Option("--num-steps", help="Integration steps along the robot.")]


# ------------------------------------------------------------------------------------------- solve

@app.command()
@_cli_errors
def solve(
    robot: RobotArg,
    joints: JointsOpt = None,
    translation: TranslationOpt = None,
    rotation_deg: RotationOpt = None,
    loads: LoadsOpt = None,
    tip_force: TipForceOpt = None,
    tip_moment: TipMomentOpt = None,
    gravity: GravityOpt = False,
    num_steps: StepsOpt = 32,
    json_output: Annotated[bool, typer.Option(
        "--json", help="Print one JSON object (SI units: tip_position in m, angles in rad) instead of tables."
    )] = False,
    plot: Annotated[Path | None, typer.Option(
        "--plot", help="Write the 3-D backbone figure to this file (.png, .pdf, .svg).")] = None,
    plot_profiles: Annotated[Path | None, typer.Option(
        "--plot-profiles", help="Write the tube angles and torsion along the arc length to this file."
    )] = None,
) -> None:
    """Solve one equilibrium: tip pose, convergence, twist and the base wrench.

    Example: ctr-jax solve huang2017 --rotation-deg -30,30 --tip-force 0,5,0

    The base wrench is the internal force and moment at s = 0 (what the robot exerts on the actuation
    unit), world frame. Exit code 3 when the Newton solve did not converge, 4 when the equilibrium is
    unstable (by default an unstable root is replaced by a stable one where the energy descent finds
    it). Runs in float64.
    """
    import numpy as np

    from ctr_jax._shooting._solve import solve as solve_equilibrium

    for path, option in ((plot, "--plot"), (plot_profiles, "--plot-profiles")):
        _check_figure_path(path, option)  # before the solve, not after it
    setup = _Setup(robot, joints, translation, rotation_deg, loads, tip_force, tip_moment, gravity, num_steps)
    eq = solve_equilibrium(setup.robot, setup.joints, setup.loads, solver=setup.solver)
    result = _solve_summary(setup, eq)
    if json_output:
        typer.echo(json.dumps(result))
    else:
        _print_solve(setup, result)
    if plot is not None or plot_profiles is not None:
        from ctr_jax._io._plot import plot_backbone, plot_tube_profiles, save_figure

        label = _load_label(setup.loads, setup.gravity)
        if plot is not None:
            save_figure(plot_backbone(eq, setup.robot, loads=setup.loads, tube_names=setup.file.tube_names,
                                      title=f"{setup.file.name}: {label}"), plot)
            _note(f"wrote {plot}", json_output)
        if plot_profiles is not None:
            save_figure(plot_tube_profiles(eq, tube_names=setup.file.tube_names,
                                           title=f"{setup.file.name}: tube angles and torsion, {label}"),
                        plot_profiles)
            _note(f"wrote {plot_profiles}", json_output)
    if not bool(np.asarray(eq.converged)):
        from ctr_jax._diagnostics import diagnose

        typer.echo("Error: the equilibrium solve did not converge (results above are not an equilibrium); "
                   "try other joints, smaller loads or --num-steps", err=True)
        hints = diagnose(setup.robot, setup.joints, setup.loads)
        if hints:
            typer.echo("Likely causes:\n" + "\n".join(f"  - {hint}" for hint in hints), err=True)
        raise typer.Exit(EXIT_NOT_CONVERGED)
    if not bool(np.asarray(eq.stable)):
        typer.echo("Error: the equilibrium found is unstable (a shape the robot cannot hold) and no stable "
                   "one was reached from it; try `ctr.equilibria` in Python to list the equilibria of "
                   "this configuration", err=True)
        raise typer.Exit(EXIT_UNSTABLE)


# ---------------------------------------------------------------------------------------------- ik

@app.command()
@_cli_errors
def ik(
    robot: RobotArg,
    target: Annotated[str, typer.Option(
        "--target", help="Tip target X,Y,Z in m, world frame.", show_default=False)],
    joints: JointsOpt = None,
    translation: TranslationOpt = None,
    rotation_deg: RotationOpt = None,
    loads: LoadsOpt = None,
    tip_force: TipForceOpt = None,
    tip_moment: TipMomentOpt = None,
    gravity: GravityOpt = False,
    num_steps: StepsOpt = 32,
    table_size: Annotated[int, typer.Option(
        "--table-size", help="Random joint values swept for the starting table.")] = 256,
    json_output: Annotated[bool, typer.Option(
        "--json", help="Print one JSON object (SI units: m, rad) instead of tables.")] = False,
) -> None:
    """Inverse kinematics under load: joint values that put the tip on --target, on a stable equilibrium.

    Example: ctr-jax ik huang2017 --target 0.01,-0.04,0.06 --tip-force 0,0.5,0

    Starts from the joints given (joint set or --translation / --rotation-deg), then from the nearest
    entries of a table of stable equilibria. Exit code 3 when the target was not reached (the closest
    point found is printed). Runs in float64.
    """
    import numpy as np

    from ctr_jax._inverse._inverse_kinematics import inverse_kinematics

    position = _numbers(target, "--target", 3, " X,Y,Z in m")
    setup = _Setup(robot, joints, translation, rotation_deg, loads, tip_force, tip_moment, gravity, num_steps)
    if table_size < 1:
        raise CLIError(f"--table-size: must be >= 1, got {table_size}")
    result = inverse_kinematics(setup.robot, np.asarray(position), setup.loads, guess=setup.joints,
                                solver=setup.solver, table_size=table_size)
    summary = {
        "robot": setup.file.name, "target": position,
        "translation": np.asarray(result.joints.translation).tolist(),
        "rotation": np.asarray(result.joints.rotation).tolist(),
        "tip_position": np.asarray(result.equilibrium.tip_position).tolist(),
        "position_error": float(result.position_error), "converged": bool(result.converged),
        "stable": bool(result.stable), "margin": float(result.equilibrium.margin),
        "tip_force": np.asarray(setup.loads.tip_force).tolist(),
        "units": {"translation": "m", "rotation": "rad", "tip_position": "m", "position_error": "m",
                  "tip_force": "N"},
    }
    if json_output:
        typer.echo(json.dumps(summary))
    else:
        names = setup.file.tube_names
        typer.echo(f"{setup.file.name}: target {_vector(np.asarray(position) * 1e3)} mm, "
                   f"{_load_label(setup.loads, setup.gravity)}")
        for name, beta, alpha in zip(names, summary["translation"], summary["rotation"]):
            typer.echo(f"  {name}: translation {beta * 1e3:.6g} mm, rotation {np.rad2deg(alpha):.6g} deg")
        typer.echo(f"  tip {_vector(np.asarray(summary['tip_position']) * 1e3)} mm, error "
                   f"{summary['position_error'] * 1e3:.3g} mm, stable {summary['stable']}")
    if not summary["converged"]:
        typer.echo("Error: the target was not reached (unreachable, or outside the limits; the closest point "
                   "found is shown)", err=True)
        raise typer.Exit(EXIT_NOT_CONVERGED)


_FIGURE_SUFFIXES = (".png", ".pdf", ".svg", ".svgz", ".eps", ".ps", ".jpg", ".jpeg", ".tif", ".tiff", ".webp")


def _check_figure_path(path: Path | None, option: str) -> None:
    """A figure file name matplotlib can write, checked before any work is done."""
    if path is None:
        return
    if path.suffix.lower() not in _FIGURE_SUFFIXES:
        raise CLIError(f"{option}: unsupported figure file type {path.suffix or '(no suffix)'!r} in {str(path)!r} "
                       f"(use one of {', '.join(_FIGURE_SUFFIXES)})")
    if path.is_dir():
        raise CLIError(f"{option}: {str(path)!r} is a folder; give a file name such as backbone.png")


def _note(message: str, quiet_stdout: bool) -> None:
    """Status lines go to stderr when stdout carries JSON."""
    typer.echo(message, err=quiet_stdout)


def _load_label(loads, gravity=None, short: bool = False) -> str:
    """Short description of a `Loads`, e.g. `F = (0, 5, 0) N, tubes' weight (g = (0, 0, -9.81) m/s^2)`;
    `gravity` (3,) m/s^2 when its `tube_distributed_force` is the tubes' weight."""
    import numpy as np

    parts = []
    force = np.asarray(loads.tip_force)
    if np.any(force):
        parts.append("F = (" + ", ".join(f"{v:g}" for v in force) + ") N")
    moment = np.asarray(loads.tip_moment)
    if np.any(moment):
        parts.append("M = (" + ", ".join(f"{v:g}" for v in moment) + ") N m")
    if loads.num_point_forces:
        parts.append(f"{loads.num_point_forces} point force(s)")
    if gravity is not None:
        parts.append("tubes' weight" + ("" if short else f" (g = {_vector(gravity, 3)} m/s^2)"))
    elif loads.tube_distributed_force is not None:
        parts.append("per-tube distributed forces")
    if np.any(np.asarray(loads.distributed_force)):
        parts.append("distributed force (" + ", ".join(f"{v:g}" for v in np.asarray(loads.distributed_force))
                     + ") N/m")
    if np.any(np.asarray(loads.distributed_moment)):
        parts.append("distributed moment (" + ", ".join(f"{v:g}" for v in np.asarray(loads.distributed_moment))
                     + ") N m/m")
    return ", ".join(parts) if parts else "unloaded"


def _solve_summary(setup: _Setup, eq) -> dict[str, Any]:
    """The JSON object of `ctr-jax solve` (SI units)."""
    import numpy as np

    def listed(x):
        return np.asarray(x, float).tolist()

    rotation = np.asarray(eq.tip_rotation, float)
    return {
        "robot": setup.file.name,
        "source": setup.file.source,
        "tube_names": list(setup.file.tube_names),
        "joint_set": setup.joint_set,
        "load_set": setup.load_set,
        "translation": listed(setup.joints.translation),
        "rotation": listed(setup.joints.rotation),
        "rotation_deg": listed(np.rad2deg(np.asarray(setup.joints.rotation))),
        "tip_force": listed(setup.loads.tip_force),
        "tip_moment": listed(setup.loads.tip_moment),
        "gravity": None if setup.gravity is None else [float(g) for g in setup.gravity],
        "gravity_source": setup.gravity_source,
        "converged": bool(np.asarray(eq.converged)),
        "num_newton_steps": int(np.asarray(eq.num_newton_steps)),
        "max_boundary_residual": float(np.max(np.abs(np.asarray(eq.boundary_residual)))),
        "stable": bool(np.asarray(eq.stable)),
        "stability_margin": float(np.asarray(eq.margin)) if np.isfinite(np.asarray(eq.margin)) else None,
        "stabilised": bool(np.asarray(eq.stabilised)),
        "tip_position": listed(eq.tip_position),
        "tip_rotation": rotation.tolist(),
        "tip_tangent": rotation[:, 2].tolist(),
        "tube_twist": listed(eq.tube_twist),
        "tube_twist_deg": listed(np.rad2deg(np.asarray(eq.tube_twist))),
        "base_force": listed(eq.internal_force[0]),
        "base_moment": listed(eq.internal_moment[0]),
        "units": {"translation": "m", "rotation": "rad", "tip_force": "N", "tip_moment": "N m",
                  "tip_position": "m", "tip_rotation": "columns: the inner tube's material axes in world",
                  "tube_twist": "rad", "base_force": "N", "base_moment": "N m",
                  "max_boundary_residual": "N m",
                  "stability_margin": "1 (conjugate-point margin: > 0 stable; NaN: not tested)",
                  "stabilised": "true: the first root found was unstable and the energy was descended "
                                "to this stable equilibrium", "gravity": "m/s^2 (the acceleration applied to the "
                  "tubes' weight, null: none)"},
    }


def _print_solve(setup: _Setup, result: dict[str, Any]) -> None:
    from rich import box
    from rich.console import Console
    from rich.table import Table

    console = Console(highlight=False, markup=False)

    def vec(values, scale=1.0, digits=4):
        return "(" + ", ".join(f"{v * scale:z.{digits}f}" for v in values) + ")"  # z: no "-0.0000"

    names = result["tube_names"]
    table = Table(title=f"{result['robot']} ({len(names)} tubes, {result['source']}; tubes {', '.join(names)})",
                  show_header=False, title_justify="left", box=box.SIMPLE)
    table.add_column(style="bold", no_wrap=True)
    table.add_column()
    if result["joint_set"]:
        table.add_row("joint set", repr(result["joint_set"]) + (" (with options)" if _joints_overridden(setup)
                                                                else ""))
    table.add_row("translation [mm]", vec(result["translation"], 1e3, 3))
    table.add_row("rotation [deg]", vec(result["rotation_deg"], 1.0, 3))
    load_set = f"set {result['load_set']!r}: " if result["load_set"] else ""
    table.add_row("loads", load_set + _load_label(setup.loads, setup.gravity, short=True))
    if result["gravity"] is not None:
        source = result["gravity_source"].replace("load set ", "set ").replace(" (applied once)", ", once")
        table.add_row("gravity [m/s^2]", f"{_vector(result['gravity'], 4)}: {source}")
    status = "yes" if result["converged"] else "NO"
    table.add_row("converged", f"{status}, {result['num_newton_steps']} Newton steps, residual "
                               f"{result['max_boundary_residual']:.1e} N m")
    if result["converged"]:
        verdict = "yes" if result["stable"] else "NO (the robot cannot hold this shape)"
        how = ", after an energy descent from an unstable root" if result["stabilised"] else ""
        table.add_row("stable", f"{verdict}, margin {result['stability_margin']:.3g}{how}")
    table.add_row("tip position [mm]", vec(result["tip_position"], 1e3))
    table.add_row("tip tangent", vec(result["tip_tangent"], 1.0, 5))
    rows = result["tip_rotation"]
    table.add_row("tip rotation (rows)", "\n".join(vec(row, 1.0, 5) for row in rows))
    table.add_row("twist [deg]", ", ".join(f"{n} {t:+z.3f}" for n, t in zip(names, result["tube_twist_deg"])))
    table.add_row("base force [N]", vec(result["base_force"], 1.0, 5))
    table.add_row("base moment [N m]", vec(result["base_moment"], 1.0, 6))
    console.print(table)


def _joints_overridden(setup: _Setup) -> bool:
    return setup.joint_options


# ------------------------------------------------------------------------------------------- sweep

class GridAxis:
    """One --grid option, `NAME[INDEX]=START:STOP:COUNT` (inclusive) or `NAME[INDEX]=A,B,C`: `key` is the
    `ctr.sweep_grid` axis name (`rotation_deg[1]`), `axis` the library's resolved `GridAxis` (field, index,
    dimension name, units), `values` the 1-D values."""

    def __init__(self, spec: str, tube_names: Sequence[str]):
        import numpy as np

        from ctr_jax._batch._grid import parse_axis

        match = re.fullmatch(r"\s*(\w+)\s*\[\s*([\w-]+)\s*\]\s*=\s*(.+?)\s*", spec)
        if not match:
            raise CLIError(f"--grid: expected NAME[INDEX]=START:STOP:COUNT or NAME[INDEX]=A,B,C (e.g. "
                           f"'rotation_deg[1]=-180:180:73'), got {spec!r}")
        kind, index, values = match.groups()
        fields = ("translation", "rotation_deg", "rotation", "tip_force", "tip_moment")
        if kind not in fields:
            raise CLIError(f"--grid: unknown variable {kind!r} in {spec!r} (choose from: {', '.join(fields)})")
        try:
            self.axis = parse_axis(f"{kind}[{index}]", tube_names)
        except ValueError as error:
            raise CLIError(f"--grid: {str(error).split(': ', 1)[1]} (in {spec!r})") from None
        self.key = f"{kind}[{self.axis.index}]"
        if ":" in values:
            parts = values.split(":")
            if len(parts) != 3:
                raise CLIError(f"--grid: expected START:STOP:COUNT in {spec!r}")
            start, stop = _numbers(parts[0], "--grid"), _numbers(parts[1], "--grid")
            try:
                count = int(parts[2])
            except ValueError:
                raise CLIError(f"--grid: COUNT must be an integer in {spec!r}") from None
            if count < 1:
                raise CLIError(f"--grid: COUNT must be >= 1 in {spec!r}")
            self.values = np.linspace(start[0], stop[0], count)
        else:
            self.values = np.asarray(_numbers(values, "--grid"), float)


def sweep_dataset(setup: _Setup, axes: Sequence[GridAxis], *, chunk_size: int = _DEFAULT_CHUNK,
                  show_progress: bool = True, folder: Path | None = None, block_size: int | None = None):
    """`ctr.sweep_grid` of the grid axes around the setup's joints and loads (the library's dataset
    layout, see `ctr.sweep_grid`), with the robot (as TOML), the fixed joints, the loads and the solve
    time as attributes. Points whose joints break the nesting rules are not solved (`valid` False); the
    attribute `invalid_points` names the first broken rule. With `folder`: solved and written in
    blocks of at most `block_size` points (`sweep_grid(output=folder)`, each block file with the
    attributes), returned as `ctr.open_sweep(folder)` opens them."""
    import equinox as eqx
    import jax.numpy as jnp
    import numpy as np

    from ctr_jax._batch._grid import AxisSweptTwiceError, grid_fields, sweep_grid
    from ctr_jax._batch._grid_files import open_sweep
    from ctr_jax._batch._sweep import NoValidElementError
    from ctr_jax._configuration import first_broken_rule
    from ctr_jax._io._robot_file import robot_to_toml
    from ctr_jax._joints import Joints

    named = {axis.key: axis.values for axis in axes}
    if len(named) != len(axes):
        raise CLIError("--grid: the same variable swept twice")

    def rule_broken_at(k: int) -> str:  # only where some point is invalid: rebuild that point's inputs
        _, _, fields = grid_fields(setup.robot, named, setup.joints, setup.loads)
        point = {name: jnp.asarray(value.reshape(-1, value.shape[-1])[k]) for name, value in fields.items()}
        loads = eqx.tree_at(lambda x: (x.tip_force, x.tip_moment), setup.loads,
                            (point["tip_force"], point["tip_moment"]))
        return first_broken_rule(setup.robot, Joints(point["translation"], point["rotation"]), loads)

    from importlib.metadata import version

    attributes = {
        "title": f"ctr_jax sweep of {setup.file.name}",
        "robot_name": setup.file.name,
        "robot_source": setup.file.source,
        "robot_toml": robot_to_toml(setup.robot, name=setup.file.name, description=setup.file.description,
                                    tube_names=setup.file.tube_names),
        "fixed_translation_m": np.asarray(setup.joints.translation, float),
        "fixed_rotation_rad": np.asarray(setup.joints.rotation, float),
        "loads": _load_label(setup.loads, setup.gravity),
        "load_set": setup.load_set or "",
        "num_steps": setup.solver.num_steps,
        "ctr_jax_version": version("ctr_jax"),
        "created": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "conventions": "SI units; world frame at the base, z along the base tangent; tubes outermost first",
    }
    started = time.perf_counter()
    try:
        dataset = sweep_grid(setup.robot, named, joints=setup.joints, loads=setup.loads, solver=setup.solver,
                             chunk_size=chunk_size, progress=show_progress, attrs=attributes, output=folder,
                             block_size=block_size)
    except AxisSweptTwiceError as error:  # the same tube's rotation in rad and in deg
        raise CLIError(f"--grid: {str(error).split(': ', 1)[1]}") from None
    except NoValidElementError:
        raise CLIError(f"no grid point has valid joints: {rule_broken_at(0)}") from None
    except FileExistsError as error:
        raise CLIError(f"--out: {str(error).split(': ', 1)[1]}") from None
    elapsed = time.perf_counter() - started
    if folder is not None:
        dataset = open_sweep(folder)
    dataset.attrs["solve_seconds"] = round(elapsed, 3)
    valid = dataset["valid"].values.reshape(-1)
    if not valid.all():
        dataset.attrs["invalid_points"] = (f"{int(np.sum(~valid))} not solved: "
                                           f"{rule_broken_at(int(np.argmin(valid)))}")
    return dataset


@app.command()
@_cli_errors
def sweep(
    robot: RobotArg,
    grid: Annotated[list[str], typer.Option(
        "--grid", "-g", help="A swept variable NAME[INDEX]=START:STOP:COUNT (inclusive) or "
        "NAME[INDEX]=A,B,C; NAME is translation (m), rotation_deg (deg), rotation (rad) with a tube index "
        "or name, or tip_force (N), tip_moment (N m) with 0-2 or x, y, z. Repeat for a grid (outer product).",
        show_default=False)],
    out: Annotated[Path, typer.Option("--out", "-o", help="netCDF file to write (e.g. results.nc).",
                                      show_default=False)],
    joints: JointsOpt = None,
    translation: TranslationOpt = None,
    rotation_deg: RotationOpt = None,
    loads: LoadsOpt = None,
    tip_force: TipForceOpt = None,
    tip_moment: TipMomentOpt = None,
    gravity: GravityOpt = False,
    num_steps: StepsOpt = 32,
    chunk_size: Annotated[int, typer.Option("--chunk-size", help="Configurations per compiled batch.")
                          ] = _DEFAULT_CHUNK,
    block_size: Annotated[int | None, typer.Option(
        "--block-size", help="Solve and write the grid in blocks of at most this many points, each its own "
        "netCDF file block-NNNNNNN.nc in the folder --out, as soon as it is solved (grids larger than memory; "
        "ctr.open_sweep(FOLDER) or `ctr-jax plot FOLDER` reads them as one).", show_default=False)] = None,
    progress: Annotated[bool, typer.Option("--progress/--no-progress", help="Show a progress bar on stderr.")
                        ] = True,
) -> None:
    """Sweep joint values and tip loads over a grid and save the equilibria as netCDF (xarray).

    Example: ctr-jax sweep huang2017 --grid "rotation_deg[1]=-180:180:73" --grid "tip_force[y]=0:2:3"
    --out results.nc

    Values not swept come from the joint and load options (as in `solve`). The dataset has one dimension
    per --grid (coordinates = the swept values) and the variables tip_position (m, with an xyz dimension),
    tip_rotation, tube_twist (rad), converged, valid, stable, margin, start, num_newton_steps, base_force
    (N), base_moment (N m).
    Points whose joints break the nesting rules are not solved (valid = False). Runs in float64.
    """
    import numpy as np

    if chunk_size < 1:
        raise CLIError(f"--chunk-size: must be >= 1, got {chunk_size}")
    setup = _Setup(robot, joints, translation, rotation_deg, loads, tip_force, tip_moment, gravity, num_steps,
                   check_joints=False)
    axes = [GridAxis(spec, setup.file.tube_names) for spec in grid]
    netcdf_name = out.suffix.lower() in (".nc", ".nc4", ".netcdf")
    if block_size is None and not netcdf_name:
        raise CLIError(f"--out: expected a netCDF file name ending in .nc, got {str(out)!r}")
    if block_size is not None:
        if block_size < 1:
            raise CLIError(f"--block-size: must be >= 1, got {block_size}")
        if netcdf_name:
            raise CLIError(f"--out: with --block-size, a folder for the block files, got the file name {str(out)!r}")
    dataset = sweep_dataset(setup, axes, chunk_size=chunk_size, show_progress=progress,
                            folder=None if block_size is None else out, block_size=block_size)
    if block_size is None:
        _write_netcdf(dataset, out)
    converged = int(np.sum(dataset["converged"].values))
    total = int(dataset["converged"].size)
    stable = int(np.sum(dataset["stable"].values))
    files = "" if block_size is None else f" ({len(list(out.glob('block-*.nc')))} block files)"
    typer.echo(f"wrote {out}{files}: {total} points ({' x '.join(str(a.values.size) for a in axes)}), "
               f"{converged} converged, {stable} stable, {dataset.attrs['solve_seconds']:.1f} s")
    if "invalid_points" in dataset.attrs:
        typer.echo(f"warning: {dataset.attrs['invalid_points']}", err=True)


@app.command("snap-risk")
@_cli_errors
def snap_risk(
    robot: RobotArg,
    grid: Annotated[list[str], typer.Option(
        "--grid", "-g", help="A swept joint NAME[INDEX]=START:STOP:COUNT (inclusive) or NAME[INDEX]=A,B,C; "
        "NAME is translation (m), rotation_deg (deg) or rotation (rad), INDEX a tube index or name. One or "
        "two of them.", show_default=False)],
    out: Annotated[Path, typer.Option("--out", "-o", help="Figure file (.png, .pdf, .svg) of the map.",
                                      show_default=False)],
    data: Annotated[Path | None, typer.Option("--data", help="Also save the map as netCDF (.nc).")] = None,
    joints: JointsOpt = None,
    translation: TranslationOpt = None,
    rotation_deg: RotationOpt = None,
    loads: LoadsOpt = None,
    tip_force: TipForceOpt = None,
    tip_moment: TipMomentOpt = None,
    gravity: GravityOpt = False,
    num_steps: StepsOpt = 32,
    num_starts: Annotated[int, typer.Option("--num-starts", help="Shooting starts per grid point.")] = 16,
    progress: Annotated[bool, typer.Option("--progress/--no-progress", help="Show a progress bar on stderr.")
                        ] = True,
) -> None:
    """Map the number of stable equilibria over a joint grid (the snap-risk map of a design).

    Example: ctr-jax snap-risk huang2017 --grid "rotation_deg[0]=-180:180:25" --grid
    "rotation_deg[1]=-180:180:25" --out snap_risk.png

    At each point the equilibria are solved from --num-starts starts (`ctr.equilibria`) and the distinct
    stable ones counted: 1 one shape, 2 or more the robot can snap between shapes there. More starts find
    more (finding all is not guaranteed). Joints not swept and the loads come from the options (as in
    `solve`). Runs in float64.
    """
    import numpy as np

    from ctr_jax._batch._multiplicity import snap_risk_map
    from ctr_jax._io._plot import plot_snap_risk, save_figure

    _check_figure_path(out, "--out")
    if data is not None and data.suffix.lower() not in (".nc", ".nc4", ".netcdf"):
        raise CLIError(f"--data: expected a netCDF file name ending in .nc, got {str(data)!r}")
    if num_starts < 1:
        raise CLIError(f"--num-starts: must be >= 1, got {num_starts}")
    setup = _Setup(robot, joints, translation, rotation_deg, loads, tip_force, tip_moment, gravity, num_steps,
                   check_joints=False)
    axes = [GridAxis(spec, setup.file.tube_names) for spec in grid]
    if not 1 <= len(axes) <= 2:
        raise CLIError(f"--grid: give one or two joint axes, got {len(axes)}")
    if any(axis.axis.field not in ("translation", "rotation", "rotation_deg") for axis in axes):
        raise CLIError("--grid: only joint axes (translation, rotation_deg, rotation) in a snap-risk map")
    named = {axis.key: axis.values for axis in axes}
    if len(named) != len(axes):
        raise CLIError("--grid: the same variable swept twice")
    dataset = snap_risk_map(setup.robot, named, joints=setup.joints, loads=setup.loads, num_starts=num_starts,
                            solver=setup.solver, progress=progress)
    save_figure(plot_snap_risk(dataset, title=f"{setup.file.name}: stable equilibria found "
                               f"({num_starts} starts per point)"), out)
    if data is not None:
        _write_netcdf(dataset, data)
    counts = dataset["num_stable"].values
    typer.echo(f"wrote {out}{f' and {data}' if data is not None else ''}: {counts.size} points, "
               f"{int(np.sum(counts >= 2))} with 2 or more stable equilibria, {int(np.sum(counts == 1))} with "
               f"one, {int(np.sum(counts == 0))} with none found, {int(np.sum(counts < 0))} not valid")


def _write_netcdf(dataset, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    encoding = {name: {"zlib": True, "complevel": 4} for name in dataset.data_vars
                if dataset[name].dtype.kind == "f"}
    dataset.to_netcdf(path, encoding=encoding)


# -------------------------------------------------------------------------------------------- plot

@app.command("plot")
@_cli_errors
def plot_command(
    results: Annotated[Path, typer.Argument(help="netCDF file written by `ctr-jax sweep` (or the folder of "
                                            "its block files, with --block-size).", show_default=False)],
    color: Annotated[str | None, typer.Option(
        "--color", "-c", help="Variable to colour by: a swept coordinate (e.g. rotation_deg_1) or a "
        "variable, with [i] to pick an entry (tube_twist[1], tip_position[z]) and _deg for degrees "
        "(tube_twist_deg[1]). Default: the last swept coordinate.")] = None,
    out: Annotated[Path | None, typer.Option(
        "--out", "-o", help="Figure file (.png, .pdf, .svg); default: RESULTS with the suffix .png.")] = None,
    title: Annotated[str | None, typer.Option("--title", help="Figure title.")] = None,
    marker: Annotated[str | None, typer.Option(
        "--marker", "-m", help="Swept coordinate (at most 8 values) drawn with a marker shape per value, e.g. "
        "tip_force_y. Default: the first swept tip force or moment with 2-8 values.")] = None,
) -> None:
    """Workspace scatter of a sweep: tip positions (3-D, top and side views) coloured by a variable, a
    marker shape per swept tip-force level."""
    _check_figure_path(out, "--out")
    import xarray as xr

    from ctr_jax._io._plot import plot_sweep, save_figure

    if results.is_dir():
        from ctr_jax._batch._grid_files import open_sweep

        try:
            dataset = open_sweep(results).load()
        except (OSError, ValueError) as error:
            raise CLIError(f"{results}: cannot read as the block files of a sweep ({_one_line(error)})") from None
    elif not results.is_file():
        raise CLIError(f"{results}: no such file")
    else:
        try:
            with xr.open_dataset(results) as opened:
                dataset = opened.load()
        except (OSError, ValueError) as error:
            raise CLIError(f"{results}: cannot read as netCDF ({_one_line(error)})") from None
    out = results.with_suffix(".png") if out is None else out
    save_figure(plot_sweep(dataset, color, title=title, marker=marker), out)
    typer.echo(f"wrote {out}")


# -------------------------------------------------------------------------------------------- demo

_DEMO_CASES = {"unloaded": "F = 0", "fy_1N": "F = (0, 1, 0) N", "fy_5N": "F = (0, 5, 0) N",
               "fy_minus_5N": "F = (0, -5, 0) N", "fx_1N": "F = (1, 0, 0) N", "fx_5N": "F = (5, 0, 0) N"}
# tip positions (mm, given to 1e-4 mm) of the reference equilibria at outer -30 / inner +30 deg
# (shared/reference/huang2017-table1.md: three independent solvers agree to better than 1e-4 mm)
_DEMO_REFERENCE = {"unloaded": (0, -47.2835, 61.9023), "fy_1N": (0, -45.0012, 64.1778),
                   "fy_5N": (0, -31.4903, 74.2967), "fy_minus_5N": (0, -54.7977, 52.7715),
                   "fx_1N": (4.7566, -47.1497, 61.7974), "fx_5N": (21.9861, -44.3630, 59.5975)}
_DEMO_FORCES = {"unloaded": "0", "fy_1N": "(0, 1, 0)", "fy_5N": "(0, 5, 0)", "fy_minus_5N": "(0, -5, 0)",
                "fx_1N": "(1, 0, 0)", "fx_5N": "(5, 0, 0)"}
_DEMO_PROFILES = {"y": ("unloaded", "fy_1N", "fy_5N", "fy_minus_5N"), "x": ("unloaded", "fx_1N", "fx_5N")}


@app.command(short_help="Run the main job on the paper's robot and loads; write tables, figures, a sweep.")
@_cli_errors
def demo(
    out: Annotated[Path, typer.Option("--out", "-o", help="Folder for the figures and the sweep.")] = Path(
        "ctr_jax_demo"),
    grid_size: Annotated[int, typer.Option("--grid-size", help="Rotations per tube in the workspace sweep.")
                         ] = 25,
) -> None:
    """The paper's robot (Huang et al. 2017, Table 1) under its tip loads: tables, figures and a sweep.

    Writes to --out: backbones.png (3-D conformations with the force arrows), tube_profiles_y.png and
    tube_profiles_x.png (tube angles and torsion along the arc length under y and x tip forces, as the
    paper's Figs. 6-7), workspace.nc and workspace.png (both base rotations swept, unloaded).
    """
    import jax.numpy as jnp
    import numpy as np
    from rich.console import Console
    from rich.table import Table

    from ctr_jax._batch._sweep import sweep as sweep_equilibria
    from ctr_jax._io._plot import plot_backbone, plot_sweep, plot_tube_profiles, save_figure, unbatch
    from ctr_jax._loads import Loads

    if grid_size < 2:
        raise CLIError(f"--grid-size: must be >= 2, got {grid_size}")
    started = time.perf_counter()
    out.mkdir(parents=True, exist_ok=True)
    setup = _Setup("huang2017", "reference", None, None, None, None, None, False, 32)
    robot, names = setup.robot, setup.file.tube_names
    console = Console(highlight=False, markup=False)
    table = Table(title="Huang et al. (2017) Table 1 robot, outer -30 deg / inner +30 deg",
                  title_justify="left")
    for column in ("F [N]", "x [mm]", "y [mm]", "z [mm]", "twist outer [deg]", "twist inner [deg]",
                   "converged"):
        table.add_column(column, justify="right")
    # the load cases side by side (one batch), with backbones for the figures
    keys = list(_DEMO_CASES)
    case_loads = {key: setup.file.loads[key] for key in keys}
    batched = sweep_equilibria(robot, setup.joints,
                               Loads(tip_force=jnp.stack([case_loads[k].tip_force for k in keys]),
                                     tip_moment=jnp.stack([case_loads[k].tip_moment for k in keys])),
                               solver=setup.solver, samples="backbone", progress=False)
    equilibria = dict(zip(keys, unbatch(batched.equilibrium)))
    deviations = []
    for key in keys:
        eq = equilibria[key]
        tip, twist = np.asarray(eq.tip_position) * 1e3, np.rad2deg(np.asarray(eq.tube_twist))
        deviations.append(float(np.max(np.abs(tip - np.asarray(_DEMO_REFERENCE[key])))))
        table.add_row(_DEMO_FORCES[key], *(f"{v:z.4f}" for v in tip), *(f"{v:+z.3f}" for v in twist),
                      "yes" if bool(eq.converged) else "NO")
    console.print(table)
    console.print(f"Largest deviation from the reference tip positions (three independent solvers, "
                  f"values given to 1e-4 mm): {max(deviations):.1e} mm")

    written = []

    def write(fig, name):
        save_figure(fig, out / name)
        written.append(out / name)

    shown = ("unloaded", "fy_5N", "fy_minus_5N", "fx_5N")
    write(plot_backbone([equilibria[k] for k in shown], robot, loads=[case_loads[k] for k in shown],
                        labels=[_DEMO_CASES[k] for k in shown], tube_names=names,
                        title="Huang et al. (2017) robot under tip forces (outer -30 / inner +30 deg)"),
          "backbones.png")
    for axis, keys in _DEMO_PROFILES.items():
        title = (f"Tube angles and torsion under tip forces along {axis} (cf. the paper's Fig. "
                 f"{6 if axis == 'y' else 7})")
        write(plot_tube_profiles([equilibria[k] for k in keys], labels=[_DEMO_CASES[k] for k in keys],
                                 tube_names=names, title=title), f"tube_profiles_{axis}.png")
    span = f"-180:180:{grid_size}"
    axes = [GridAxis(f"rotation_deg[0]={span}", names), GridAxis(f"rotation_deg[1]={span}", names)]
    sweep_setup = _Setup("huang2017", "reference", None, None, "unloaded", None, None, False, 32)
    dataset = sweep_dataset(sweep_setup, axes, chunk_size=_DEFAULT_CHUNK, show_progress=True)
    _write_netcdf(dataset, out / "workspace.nc")
    written.append(out / "workspace.nc")
    write(plot_sweep(dataset, "tube_twist_deg[1]", title="Workspace of the Huang et al. (2017) robot, "
                     "unloaded, both base rotations swept"), "workspace.png")
    console.print(f"workspace: {int(dataset['converged'].sum())} of {dataset['converged'].size} converged")
    for path in written:
        console.print(f"wrote {path}")
    console.print(f"demo done in {time.perf_counter() - started:.1f} s")


# ---------------------------------------------------------------------------------- presets, info

@app.command("design")
@_cli_errors
def design_command(
    task_file: Annotated[Path, typer.Argument(help="A design file: a task in TOML with a [design] table.",
                                              show_default=False)],
    out: Annotated[Path, typer.Option("--out", "-o", help="Folder for designed.toml, report.txt, design.png.",
                                      show_default=False)],
    num_steps: Annotated[int, typer.Option("--num-steps", help="Integration steps of every equilibrium.")] = 24,
    certify: Annotated[bool, typer.Option("--certify/--no-certify", help="Run the snap-free certificate.")] = True,
    certificate_rotations: Annotated[int, typer.Option("--certificate-rotations",
                                                       help="Relative rotations per tube checked.")] = 12,
    max_evaluations: Annotated[int, typer.Option("--max-evaluations", help="Model evaluations allowed.")] = 300,
    progress: Annotated[bool, typer.Option("--progress/--no-progress", help="Print each iteration on stderr.")
                        ] = True,
) -> None:
    """Design tubes for a task: the free tube parameters and every target's joints (ctr.design).

    Example: ctr-jax design task.toml --out designed/

    The file holds a DesignTask (targets, loads, cones, joint range, margins) and a [design] table (the
    starting robot, the free parameters and their bounds); see docs/guides/design.md. Writes
    designed.toml (the robot, with the joints of each target), report.txt and design.png. Exit code 3 when
    the design does not meet the task (the report says what is violated).
    """
    import jax

    from ctr_jax._design._design import design, design_report
    from ctr_jax._design._file import load_design_file
    from ctr_jax._io._plot import plot_design, save_figure
    from ctr_jax._io._robot_file import save_robot
    from ctr_jax._shooting._settings import ShootingSolver
    from ctr_jax._shooting._solve import solve

    if num_steps < 1:
        raise CLIError(f"--num-steps: must be >= 1, got {num_steps}")
    loaded = load_design_file(task_file)
    solver = ShootingSolver(num_steps=num_steps)
    result = design(loaded.robot, loaded.task, solver=solver, certify=certify,
                    certificate_rotations=certificate_rotations, max_evaluations=max_evaluations,
                    progress=progress, **loaded.options)
    out.mkdir(parents=True, exist_ok=True)
    joints = {f"target_{k}": jax.tree_util.tree_map(lambda x, k=k: x[k], result.joints)
              for k in range(loaded.task.num_targets)}
    save_robot(result.robot, out / "designed.toml", joints=joints)
    report = design_report(result, loaded.task)
    (out / "report.txt").write_text(report, encoding="utf-8")
    backbones = None
    if loaded.task.num_targets:
        import jax.numpy as jnp

        from ctr_jax._loads import Loads

        backbones = jax.vmap(lambda j, f: solve(result.robot, j, Loads(tip_force=f), solver=solver))(
            result.joints, jnp.asarray(loaded.task.tip_forces))
    save_figure(plot_design(result, loaded.task, backbones, title=f"{loaded.robot_name}: designed"), out / "design.png")
    typer.echo(report, nl=False)
    typer.echo(f"wrote {out / 'designed.toml'}, {out / 'report.txt'}, {out / 'design.png'}")
    if not result.feasible:
        raise typer.Exit(EXIT_NOT_CONVERGED)


@app.command()
@_cli_errors
def presets(
    name: Annotated[str | None, typer.Argument(help="A preset to print (its TOML) or copy.")] = None,
    out: Annotated[Path | None, typer.Option("--out", "-o", help="Copy the preset's TOML to this file.")
                   ] = None,
) -> None:
    """List the robot presets shipped with ctr_jax, print one, or copy it to a file to edit."""
    import ctr_jax._io._robot_file as files

    if name is None:
        if out is not None:
            raise CLIError("--out: name the preset to copy, e.g. `ctr-jax presets huang2017 --out "
                           "my_robot.toml`")
        for preset in files.list_presets():
            info = files.load_robot_file(preset)
            typer.echo(f"{preset:14} {info.robot.num_tubes} tubes  {info.description}")
        return
    text = files.preset_path(name).read_text(encoding="utf-8")
    if out is None:
        typer.echo(text, nl=False)
    else:
        out.write_text(text, encoding="utf-8")
        typer.echo(f"wrote {out}")


@app.command()
@_cli_errors
def info(robot: RobotArg) -> None:
    """Check a robot file and show its tubes (lengths, precurvature, stiffness), joint sets and load sets."""
    import numpy as np
    from rich import box
    from rich.console import Console
    from rich.table import Table

    import ctr_jax._io._robot_file as files
    from ctr_jax._diagnostics import diagnose
    from ctr_jax._robot import describe_precurvature

    content = files.load_robot_file(robot)
    console = Console(highlight=False, markup=False)
    tubes = content.robot.tubes
    console.print(f"{content.name}: {content.description or content.source}")
    geometry = Table(title="tubes, outermost first", title_justify="left", box=box.SIMPLE_HEAD)
    for column in ("tube", "L [mm]", "precurvature"):
        geometry.add_column(column, no_wrap=column != "precurvature")
    for tube, name in zip(tubes, content.tube_names):
        geometry.add_row(name, f"{float(tube.length) * 1e3:g}", describe_precurvature(tube))
    console.print(geometry)
    console.print("precurvature: from each tube's base, about its own x axis (kappa_x, 1/m)")
    material = Table(title="stiffness and mass", title_justify="left", box=box.SIMPLE_HEAD)
    for column in ("tube", "EI [N m^2]", "GJ [N m^2]", "GJ/EI", "OD/ID [mm]", "E [GPa]", "mass [g/m]"):
        material.add_column(column, no_wrap=True)
    for tube, name in zip(tubes, content.tube_names):
        ei, gj = float(tube.bending_stiffness), float(tube.torsional_stiffness)
        od, id_ = float(tube.outer_diameter), float(tube.inner_diameter)
        known = not (math.isnan(od) or math.isnan(id_))
        modulus = ei / (math.pi * (od**4 - id_**4) / 64) / 1e9 if known else math.nan
        material.add_row(name, f"{ei:.4g}", f"{gj:.4g}", f"{gj / ei:.3g}",
                         f"{od * 1e3:g}/{id_ * 1e3:g}" if known else "-", f"{modulus:.3g}" if known else "-",
                         f"{float(tube.linear_density) * 1e3:.4g}")
    console.print(material)
    if content.joints:
        sets = Table(title="joint sets (the first is the default)", title_justify="left", box=box.SIMPLE_HEAD)
        for column in ("joints", "translation [mm]", "rotation [deg]"):
            sets.add_column(column)
        for set_name, joint_set in content.joints.items():
            sets.add_row(set_name, ", ".join(f"{v:g}" for v in np.round(np.asarray(joint_set.translation) * 1e3, 3)),
                         ", ".join(f"{v:g}" for v in np.round(np.rad2deg(np.asarray(joint_set.rotation)), 3)))
        console.print(sets)
    if content.loads:
        sets = Table(title="load sets", title_justify="left", box=box.SIMPLE_HEAD)
        for column in ("loads", "what"):
            sets.add_column(column)
        for set_name, load_set in content.loads.items():
            sets.add_row(set_name, _load_label(load_set, content.load_gravity.get(set_name)))
        console.print(sets)
    for hint in diagnose(content.robot, content.default_joints(), None):
        console.print(f"warning: {hint}")
    console.print(f"presets: {', '.join(files.list_presets())}", style="dim")


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
