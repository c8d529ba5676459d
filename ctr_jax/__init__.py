"""ctr_jax: differentiable, batched equilibria of loaded concentric-tube robots in JAX."""

import importlib.metadata

from . import datasets as datasets
from ._calibration import Calibration as Calibration
from ._calibration import calibrate as calibrate
from ._calibration import predict_tip_positions as predict_tip_positions
from ._calibration import rigid_registration as rigid_registration
from ._derivatives import compliance as compliance
from ._derivatives import jacobian as jacobian
from ._derivatives import stiffness as stiffness
from ._diagnostics import diagnose as diagnose
from ._energy import EnergySolution as EnergySolution
from ._energy import SaddleFreeNewton as SaddleFreeNewton
from ._energy import potential_energy as potential_energy
from ._energy import solve_energy as solve_energy
from ._equilibrium import Equilibrium as Equilibrium
from ._force_estimation import ForceEstimate as ForceEstimate
from ._force_estimation import estimate_tip_force as estimate_tip_force
from ._grid import sweep_grid as sweep_grid
from ._grid_files import open_sweep as open_sweep
from ._integrate import RK4 as RK4
from ._inverse_kinematics import IKStep as IKStep
from ._inverse_kinematics import InverseKinematics as InverseKinematics
from ._inverse_kinematics import SeedTable as SeedTable
from ._inverse_kinematics import ik_seed_table as ik_seed_table
from ._inverse_kinematics import ik_step as ik_step
from ._inverse_kinematics import inverse_kinematics as inverse_kinematics
from ._inverse_kinematics import solve_with_jacobian as solve_with_jacobian
from ._joint_limits import JointLimits as JointLimits
from ._joints import Joints as Joints
from ._joints import UnitWarning as UnitWarning
from ._loads import STANDARD_GRAVITY as STANDARD_GRAVITY
from ._loads import Loads as Loads
from ._loads import gravity_force as gravity_force
from ._multiplicity import Equilibria as Equilibria
from ._multiplicity import count_stable_equilibria as count_stable_equilibria
from ._multiplicity import equilibria as equilibria
from ._multiplicity import snap_risk_map as snap_risk_map
from ._robot import Robot as Robot
from ._robot import Tube as Tube
from ._robot_file import RobotFile as RobotFile
from ._robot_file import RobotFileError as RobotFileError
from ._robot_file import list_presets as list_presets
from ._robot_file import load_robot as load_robot
from ._robot_file import load_robot_file as load_robot_file
from ._robot_file import save_robot as save_robot
from ._shooting import ShootingSolver as ShootingSolver
from ._shooting import solve as solve
from ._snapping import PathTrace as PathTrace
from ._snapping import Snap as Snap
from ._snapping import trace_path as trace_path
from ._stability import Stability as Stability
from ._stability import stability as stability
from ._sweep import COLD as COLD
from ._sweep import NEIGHBOUR as NEIGHBOUR
from ._sweep import RAMPED as RAMPED
from ._sweep import STABILISED as STABILISED
from ._sweep import ZERO_GUESS as ZERO_GUESS
from ._sweep import Start as Start
from ._sweep import Sweep as Sweep
from ._sweep import sweep as sweep

__version__ = importlib.metadata.version("ctr_jax")

_PLOTTING = ("plot_backbone", "plot_tube_profiles", "plot_workspace", "plot_sweep", "plot_snap_risk")


# the dataset loaders moved to `ctr_jax.datasets`; the old top-level names still work, with a warning
_MOVED_TO_DATASETS = ("CometSession", "comet_joints", "load_comet_dataset", "load_comet_session")


def __getattr__(name):  # the plotting functions import matplotlib on first use, not at `import ctr_jax`
    if name in _PLOTTING:
        from . import _plot

        return getattr(_plot, name)
    if name in _MOVED_TO_DATASETS:
        import warnings

        warnings.warn(f"ctr_jax.{name} is deprecated: use ctr_jax.datasets.{name}", DeprecationWarning,
                      stacklevel=2)
        return getattr(datasets, name)
    raise AttributeError(f"module 'ctr_jax' has no attribute {name!r}")


def __dir__():  # the lazy plotting functions too, for tab completion and dir(ctr_jax)
    return sorted(set(globals()) | set(_PLOTTING))
