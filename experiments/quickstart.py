"""Quick start: the paper's Table 1 robot under tip loads, its tip Jacobian, and a batched sweep.

    python experiments/quickstart.py
"""

import jax

jax.config.update("jax_enable_x64", True)  # float64 for accuracy work (float32 works to ~1e-4 mm here)

import jax.numpy as jnp  # noqa: E402

import ctr_jax as ctr  # noqa: E402

tube = ctr.Tube(length=0.084, curved_length=0.084, curvature=1 / 0.060,
                bending_stiffness=0.0202, torsional_stiffness=0.0156)
robot = ctr.Robot(tubes=(tube, tube))  # outermost first
joints = ctr.Joints(translation=jnp.array([0.0, 0.0]), rotation=jnp.deg2rad(jnp.array([-30.0, 30.0])))

print("tip force (N)      tip position (mm)               twist outer/inner (deg)  converged")
for force in ([0, 0, 0], [0, 1, 0], [0, 5, 0], [0, -5, 0], [1, 0, 0], [5, 0, 0]):
    eq = ctr.solve(robot, joints, ctr.Loads(tip_force=jnp.asarray(force, float)))
    tip = eq.tip_position * 1e3
    twist = jnp.rad2deg(eq.tube_twist)
    print(f"{str(force):18} ({tip[0]:8.4f}, {tip[1]:8.4f}, {tip[2]:8.4f})   "
          f"{twist[0]:+8.3f} / {twist[1]:+8.3f}       {bool(eq.converged)}")


def tip_from_rotation(rotation):
    return ctr.solve(robot, ctr.Joints(jnp.zeros(2), rotation), ctr.Loads(tip_force=jnp.array([0, 1.0, 0])),
                     samples="tip").tip_position


print("d tip / d rotation (mm/rad), implicit differentiation:\n",
      jax.jacfwd(tip_from_rotation)(joints.rotation) * 1e3)

rotations = jnp.stack([jnp.zeros(73), jnp.deg2rad(jnp.linspace(-180, 180, 73))], axis=1)
sweep = jax.jit(jax.vmap(lambda r: ctr.solve(robot, ctr.Joints(jnp.zeros(2), r), samples="tip")))(rotations)
print(f"sweep of the inner tube's rotation over 73 angles: {int(sweep.converged.sum())} converged, "
      f"tip z from {float(sweep.tip_position[:, 2].min()) * 1e3:.2f} to "
      f"{float(sweep.tip_position[:, 2].max()) * 1e3:.2f} mm")
