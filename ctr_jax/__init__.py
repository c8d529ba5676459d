"""ctr_jax: differentiable, batched equilibria of loaded concentric-tube robots in JAX."""

import importlib.metadata

from . import datasets as datasets
from ._batch._grid import sweep_grid as sweep_grid
from ._batch._grid_files import open_sweep as open_sweep
from ._batch._multiplicity import Equilibria as Equilibria
from ._batch._multiplicity import StableCounts as StableCounts
from ._batch._multiplicity import count_stable_equilibria as count_stable_equilibria
from ._batch._multiplicity import equilibria as equilibria
from ._batch._multiplicity import snap_risk_map as snap_risk_map
from ._batch._snapping import PathTrace as PathTrace
from ._batch._snapping import Snap as Snap
from ._batch._snapping import trace_path as trace_path
from ._batch._sweep import Start as Start
from ._batch._sweep import Sweep as Sweep
from ._batch._sweep import sweep as sweep
from ._design._certificate import SnapCertificate as SnapCertificate
from ._design._certificate import snap_free_certificate as snap_free_certificate
from ._design._design import Design as Design
from ._design._design import design as design
from ._design._file import DesignFile as DesignFile
from ._design._file import load_design_file as load_design_file
from ._design._space import NITINOL as NITINOL
from ._design._space import Material as Material
from ._design._task import DesignTask as DesignTask
from ._design._task import KeepOut as KeepOut
from ._diagnostics import diagnose as diagnose
from ._energy._minimise import EnergySolution as EnergySolution
from ._energy._minimise import SaddleFreeNewton as SaddleFreeNewton
from ._energy._minimise import solve_energy as solve_energy
from ._energy._potential import potential_energy as potential_energy
from ._equilibrium import Equilibrium as Equilibrium
from ._inverse._calibration import Calibration as Calibration
from ._inverse._calibration import calibrate as calibrate
from ._inverse._calibration import predict_tip_positions as predict_tip_positions
from ._inverse._calibration import rigid_registration as rigid_registration
from ._inverse._force_estimation import ForceEstimate as ForceEstimate
from ._inverse._force_estimation import estimate_tip_force as estimate_tip_force
from ._inverse._ik_step import IKStep as IKStep
from ._inverse._ik_step import ik_step as ik_step
from ._inverse._inverse_kinematics import InverseKinematics as InverseKinematics
from ._inverse._inverse_kinematics import inverse_kinematics as inverse_kinematics
from ._inverse._joint_limits import JointLimits as JointLimits
from ._inverse._seed_table import SeedTable as SeedTable
from ._inverse._seed_table import ik_seed_table as ik_seed_table
from ._io._robot_file import RobotFile as RobotFile
from ._io._robot_file import RobotFileError as RobotFileError
from ._io._robot_file import list_presets as list_presets
from ._io._robot_file import load_robot as load_robot
from ._io._robot_file import load_robot_file as load_robot_file
from ._io._robot_file import save_robot as save_robot
from ._joints import Joints as Joints
from ._joints import UnitWarning as UnitWarning
from ._loads import STANDARD_GRAVITY as STANDARD_GRAVITY
from ._loads import Loads as Loads
from ._loads import gravity_force as gravity_force
from ._robot import Robot as Robot
from ._robot import Tube as Tube
from ._rod._integrate import RK4 as RK4
from ._shooting._derivatives import compliance as compliance
from ._shooting._derivatives import jacobian as jacobian
from ._shooting._derivatives import stiffness as stiffness
from ._shooting._root_finders import Broyden as Broyden
from ._shooting._root_finders import Newton as Newton
from ._shooting._settings import ShootingSolver as ShootingSolver
from ._shooting._solve import solve as solve
from ._shooting._stability import Stability as Stability
from ._shooting._stability import stability as stability
from ._shooting._warm_solve import EquilibriumWithJacobian as EquilibriumWithJacobian
from ._shooting._warm_solve import solve_with_jacobian as solve_with_jacobian

__version__ = importlib.metadata.version("ctr_jax")

_PLOTTING = ("plot_backbone", "plot_design", "plot_tube_profiles", "plot_workspace", "plot_sweep", "plot_snap_risk")


def __getattr__(name):  # the plotting functions import matplotlib on first use, not at `import ctr_jax`
    if name in _PLOTTING:
        from ._io import _plot

        return getattr(_plot, name)
    raise AttributeError(f"module 'ctr_jax' has no attribute {name!r}")


def __dir__():  # the lazy plotting functions too, for tab completion and dir(ctr_jax)
    return sorted(set(globals()) | set(_PLOTTING))
