"""ctr_jax: differentiable, batched equilibria of loaded concentric-tube robots in JAX."""

import importlib.metadata

from ._equilibrium import Equilibrium as Equilibrium
from ._integrate import RK4 as RK4
from ._joints import Joints as Joints
from ._loads import STANDARD_GRAVITY as STANDARD_GRAVITY
from ._loads import Loads as Loads
from ._loads import gravity_force as gravity_force
from ._robot import Robot as Robot
from ._robot import Tube as Tube
from ._shooting import ShootingSolver as ShootingSolver
from ._shooting import solve as solve

__version__ = importlib.metadata.version("ctr_jax")
