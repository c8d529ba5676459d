"""ctr.sweep and ctr.sweep_grid: equal to single solves, chunking/sharding invariance, continuation."""

import dataclasses
import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import xarray as xr

import ctr_jax as ctr
from helpers import reference_robot, three_tube_robot

SOLVER = ctr.ShootingSolver(num_steps=16)


def grid_inputs():
    rotation = jnp.deg2rad(jnp.stack([jnp.zeros(7), jnp.linspace(-120.0, 120.0, 7)], -1))[:, None, :]
    force = jnp.stack([jnp.zeros(3), jnp.array([-1.0, 0.0, 1.5]), jnp.zeros(3)], -1)
    return ctr.Joints(jnp.zeros_like(rotation), rotation), ctr.Loads(tip_force=force)


def test_sweep_broadcasts_and_equals_single_solves():
    robot = reference_robot()
    joints, loads = grid_inputs()
    result = ctr.sweep(robot, joints, loads, solver=SOLVER, chunk_size=8, progress=True)
    assert result.shape == (7, 3)
    assert result.equilibrium.tip_position.shape == (7, 3, 3)
    assert bool(np.all(result.converged)) and np.all(result.start == ctr.Start.COLD)
    for i, k in [(0, 0), (3, 1), (6, 2)]:
        single = ctr.solve(robot, ctr.Joints(joints.translation[i, 0], joints.rotation[i, 0]),
                           ctr.Loads(tip_force=loads.tip_force[k]), solver=SOLVER)
        np.testing.assert_allclose(result.equilibrium.tip_position[i, k], single.tip_position, atol=1e-14)
        np.testing.assert_allclose(result.equilibrium.tube_twist[i, k], single.tube_twist, atol=1e-13)
    # the default chunk: one call of 32 (21 padded to a power of two)
    other = ctr.sweep(robot, joints, loads, solver=SOLVER, progress=False)
    np.testing.assert_allclose(other.equilibrium.tip_position, result.equilibrium.tip_position, atol=1e-14)


def test_batches_smaller_than_a_chunk_are_padded_to_a_power_of_two():
    from ctr_jax._batch._batching import batch_size

    assert [batch_size(n, 1024) for n in (1, 3, 8, 9, 21, 32, 33, 600, 1024, 5000)] == [
        8, 8, 8, 16, 32, 32, 64, 1024, 1024, 1024]
    assert batch_size(21, 21) == 21 and batch_size(5, 6) == 6  # never above the chunk size asked for


def test_invalid_elements_are_flagged_not_fatal():
    robot = ctr.Robot(tubes=(ctr.Tube(length=0.05, curved_length=0.05, curvature=10.0, bending_stiffness=0.02,
                                      torsional_stiffness=0.015),
                             ctr.Tube(length=0.08, curved_length=0.03, curvature=20.0, bending_stiffness=0.01,
                                      torsional_stiffness=0.008)))
    # the middle element breaks the nesting order (outer base behind the inner one)
    joints = ctr.Joints(jnp.array([[0.0, -0.01], [-0.02, -0.01], [-0.01, -0.02]]), jnp.zeros((3, 2)))
    result = ctr.sweep(robot, joints, solver=SOLVER, progress=False)
    assert result.valid.tolist() == [True, False, True]
    assert result.converged.tolist() == [True, False, True]
    assert np.all(np.isnan(np.asarray(result.equilibrium.tip_position[1])))
    single = ctr.solve(robot, ctr.Joints(joints.translation[2], joints.rotation[2]), solver=SOLVER)
    np.testing.assert_allclose(result.equilibrium.tip_position[2], single.tip_position, atol=1e-14)


def test_continuation_starts_from_the_neighbour_and_agrees():
    robot = reference_robot()
    joints, loads = grid_inputs()
    cold = ctr.sweep(robot, joints, loads, solver=SOLVER, progress=False)
    warm = ctr.sweep(robot, joints, loads, solver=SOLVER, continuation_axis=0, progress=False)
    assert np.all(warm.start[0] == ctr.Start.COLD) and np.all(warm.start[1:] == ctr.Start.NEIGHBOUR)
    np.testing.assert_allclose(warm.equilibrium.tip_position, cold.equilibrium.tip_position, atol=1e-12)


def test_continuation_stabilises_in_line_only_where_a_line_needs_it():
    """With stability="ensure" every line is first followed with the test only, and the lines with an
    element that is not stable are followed again with the energy descent in the line: the result
    must be that of stabilising every line (`_follow_lines` with "ensure"), element by element."""
    from ctr_jax._batch import _sweep

    robot = reference_robot()
    # line 0 starts at the half turn (0 / 180 deg), where the root from the default guess is the straight,
    # unstable shape (test_physical_equilibria.py); line 1 stays within +-30 deg, stable throughout
    angles = jnp.deg2rad(jnp.stack([jnp.linspace(180.0, 240.0, 25), jnp.linspace(-30.0, 30.0, 25)], -1))
    rotation = jnp.stack([jnp.zeros_like(angles), angles], -1)  # (25 samples, 2 lines, 2 tubes)
    joints = ctr.Joints(jnp.zeros_like(rotation), rotation)
    path = ctr.sweep(robot, joints, solver=SOLVER, continuation_axis=0, progress=False)
    assert bool(np.all(path.stable))
    assert path.start[0, 0] == ctr.Start.STABILISED and not np.any(path.start[:, 1] == ctr.Start.STABILISED)
    # the reference: every line stabilised in the line, 8 lines (the sweep's padded width: one program)
    lines = jnp.concatenate([rotation, jnp.broadcast_to(rotation[:, 1:], (25, 6, 2))], axis=1)
    loads = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (25, 8) + jnp.shape(x)), ctr.Loads())
    reference = _sweep._follow_lines(robot, ctr.Joints(jnp.zeros_like(lines), lines), loads, SOLVER, "tip")
    np.testing.assert_allclose(path.equilibrium.tip_position, reference.tip_position[:, :2], rtol=0, atol=1e-12)
    np.testing.assert_array_equal(path.equilibrium.stabilised, reference.stabilised[:, :2])


def test_continuation_and_ramping_recover_loads_a_cold_start_fails_on():
    ei, length = 0.02, 0.1
    tube = ctr.Tube(length=length, curved_length=0.0, curvature=0.0, bending_stiffness=ei,
                    torsional_stiffness=0.015)
    robot = ctr.Robot(tubes=(tube,))
    forces = jnp.stack([jnp.zeros(6), jnp.linspace(0.0, 5.0, 6) * ei / length**2, jnp.zeros(6)], -1)
    joints = ctr.Joints(jnp.zeros(1), jnp.zeros(1))
    loads = ctr.Loads(tip_force=forces)
    # the search alone (no retries, no descent to a stable equilibrium) fails on the largest load
    search_only = ctr.ShootingSolver(num_steps=SOLVER.num_steps, stability="check")
    cold = ctr.sweep(robot, joints, loads, solver=search_only, retry_with_load_steps=0, retry_from_zero_guess=False,
                     progress=False)
    assert not bool(cold.converged[-1])
    path = ctr.sweep(robot, joints, loads, solver=SOLVER, continuation_axis=0, retry_with_load_steps=0,
                     retry_from_zero_guess=False, progress=False)
    assert bool(np.all(path.converged))
    retried = ctr.sweep(robot, joints, loads, solver=SOLVER, progress=False)
    assert bool(np.all(retried.converged)) and retried.start[-1] == ctr.Start.RAMPED
    np.testing.assert_allclose(retried.equilibrium.tip_position, path.equilibrium.tip_position, atol=1e-9)


def test_elements_the_default_guess_misses_are_retried_from_the_zero_guess():
    # soft nylon tubes with long transmissions: at these relative rotations the default (torsionally
    # rigid) guess does not converge and the zero guess does; the sweep must say which start it used
    tubes = [ctr.Tube.from_geometry(length, 0.05, kappa, od, id_, 1935e6, shear_modulus=1935e6 / 4)
             for length, kappa, od, id_ in ((0.14, 12.0, 3.30e-3, 2.792e-3), (0.22, 18.0, 2.64e-3, 2.132e-3))]
    robot = ctr.Robot(tubes)
    translation = jnp.asarray([0.04 + 0.05 - 0.14, 0.04 + 0.05 - 0.22])  # flush ends, 90 mm exposed
    rotation = jnp.stack([jnp.zeros(3), jnp.asarray([0.0, 0.5, -0.5])], axis=1)
    joints = ctr.Joints(jnp.broadcast_to(translation, (3, 2)), rotation)
    # not even the load-ramping retry finds these two from Newton's iteration (Broyden's, the default
    # cold_root_finder, finds them); the retries are tested here, so the descent to a stable equilibrium (the
    # last pass of a default sweep) is left out
    search_only = ctr.ShootingSolver(num_steps=SOLVER.num_steps, stability="check",
                                      cold_root_finder=ctr.Newton())
    without = ctr.sweep(robot, joints, solver=search_only, retry_from_zero_guess=False, progress=False)
    missed = ~np.asarray(without.converged)
    np.testing.assert_array_equal(missed, [False, True, True])  # the planar one converges from either guess
    result = ctr.sweep(robot, joints, solver=search_only, progress=False)
    assert bool(np.all(result.converged))
    np.testing.assert_array_equal(result.start, np.where(missed, ctr.Start.ZERO_GUESS, ctr.Start.COLD))
    for k in np.flatnonzero(missed):
        single = ctr.solve(robot, ctr.Joints(translation, rotation[k]), solver=search_only, samples="tip",
                           guess=jnp.zeros(4))
        np.testing.assert_allclose(result.equilibrium.tip_position[k], single.tip_position, rtol=0, atol=1e-12)
    ok = ~missed
    np.testing.assert_array_equal(result.equilibrium.tip_position[ok], without.equilibrium.tip_position[ok])


def test_sweep_grid_dataset_round_trips_through_netcdf(tmp_path):
    robot = reference_robot()
    axes = {"rotation_deg[1]": np.linspace(-90.0, 90.0, 5), "tip_force[1]": [0.0, 1.0]}
    data = ctr.sweep_grid(robot, axes, solver=SOLVER, progress=False)
    assert data["tip_position"].dims == ("rotation_deg_1", "tip_force_y", "xyz")
    np.testing.assert_allclose(data["rotation_deg_1"], axes["rotation_deg[1]"])
    single = ctr.solve(robot, ctr.Joints(jnp.zeros(2), jnp.deg2rad(jnp.array([0.0, 45.0]))),
                       ctr.Loads(tip_force=jnp.array([0.0, 1.0, 0.0])), solver=SOLVER)
    np.testing.assert_allclose(data["tip_position"].sel(rotation_deg_1=45.0, tip_force_y=1.0), single.tip_position,
                               atol=1e-14)
    np.testing.assert_allclose(data["base_moment"].sel(rotation_deg_1=45.0, tip_force_y=1.0), single.base_moment,
                               atol=1e-14)
    # the stability verdict travels with the dataset (every point of this grid is stable)
    assert bool(data["stable"].all()) and bool((data["margin"] > 0).all())
    np.testing.assert_allclose(float(data["margin"].sel(rotation_deg_1=45.0, tip_force_y=1.0)), float(single.margin),
                               rtol=1e-9)
    # the full joint values of every point, the tube coordinate by name, labelled coordinates
    np.testing.assert_allclose(np.rad2deg(data["rotation"].sel(rotation_deg_1=45.0, tip_force_y=1.0)), [0, 45])
    assert list(data["tube"].values) == ["tube0", "tube1"] and data["tip_rotation"].dims[-2:] == ("row", "col")
    assert data["tip_force_y"].attrs == {"units": "N", "long_name": "tip force, y component"}
    path = tmp_path / "sweep.nc"
    data.to_netcdf(path)
    with xr.open_dataset(path) as loaded:
        xr.testing.assert_allclose(loaded.load(), data)


def test_sweep_grid_written_in_blocks_opens_as_the_whole_grid(tmp_path, monkeypatch):
    """`output=FOLDER`: the grid solved and saved block by block (here 5 blocks of one rotation each),
    `ctr.open_sweep` gives the Dataset of the in-memory sweep (lazily with dask, in memory without);
    a folder holding blocks is refused, a missing block is named."""
    import dask.array

    robot = reference_robot()
    axes = {"rotation_deg[1]": np.linspace(-90.0, 90.0, 5), "tip_force[1]": [0.0, 1.0]}
    whole = ctr.sweep_grid(robot, axes, solver=SOLVER, chunk_size=8, progress=False)
    folder = ctr.sweep_grid(robot, axes, output=tmp_path / "grid", block_size=3, solver=SOLVER, chunk_size=8,
                            progress=False)
    files = sorted(folder.glob("block-*.nc"))
    assert len(files) == 5
    with xr.open_dataset(files[3]) as block:
        assert block.sizes["rotation_deg_1"] == 1 and block.sizes["tip_force_y"] == 2
        assert list(block.attrs["block_start"]) == [3, 0] and block.attrs["written_by_process"] == 0
    back = ctr.open_sweep(folder)
    assert isinstance(back["tip_position"].data, dask.array.Array)  # on disk until used
    xr.testing.assert_equal(back.load(), whole)
    assert back["tip_force_y"].attrs == whole["tip_force_y"].attrs and "block_index" not in back.attrs
    with monkeypatch.context() as without_dask:
        without_dask.setitem(sys.modules, "dask", None)  # `import dask` raises ImportError
        in_memory = ctr.open_sweep(folder)
    assert isinstance(in_memory["tip_position"].data, np.ndarray)
    xr.testing.assert_equal(in_memory, whole)
    with pytest.raises(FileExistsError, match="already holds block files"):
        ctr.sweep_grid(robot, axes, output=folder, solver=SOLVER, progress=False)
    files[2].unlink()
    with pytest.raises(FileNotFoundError, match="lacks 1 of 5 blocks .*block-0000002.nc"):
        ctr.open_sweep(folder)
    with pytest.raises(ValueError, match="block_size applies only with output"):
        ctr.sweep_grid(robot, axes, block_size=3, solver=SOLVER, progress=False)


def test_a_block_without_valid_joints_is_written_as_points_not_solved(tmp_path):
    """The paper's tubes are equally long, so an inner tube translated back ends behind the outer one
    (the nesting rules): in memory those grid points are not solved (`valid` False, the rest is). In
    blocks of one translation each, the first block holds only such points; it is written as points
    not solved (no error, nothing solved there), and the grid opens equal to the in-memory one."""
    robot = reference_robot()
    axes = {"translation[1]": [-0.01, 0.0], "rotation_deg[1]": [0.0, 90.0]}
    whole = ctr.sweep_grid(robot, axes, solver=SOLVER, chunk_size=8, progress=False)
    assert not whole["valid"].values[0].any() and whole["valid"].values[1].all()
    folder = ctr.sweep_grid(robot, axes, output=tmp_path / "grid", block_size=2, solver=SOLVER, chunk_size=8,
                            progress=False)
    assert len(list(folder.glob("block-*.nc"))) == 2
    back = ctr.open_sweep(folder).load()
    assert back.sizes == whole.sizes and not np.asarray(back["converged"].values[0]).any()
    for name, value in whole.data_vars.items():
        assert back[name].dtype == value.dtype, name
        if value.dtype.kind in "fb":  # NaN and False where not solved
            np.testing.assert_array_equal(back[name].values, value.values, err_msg=name)
        else:  # counts and codes of the solved points (an unsolved point in memory carries its stand-in's)
            np.testing.assert_array_equal(back[name].values[1], value.values[1], err_msg=name)
    with pytest.raises(ValueError, match="no element of the batch passes"):  # in memory: nothing valid at all
        ctr.sweep_grid(robot, {"translation[1]": [-0.01]}, solver=SOLVER, chunk_size=8, progress=False)


def test_grid_blocks_tile_the_grid_and_keep_continuation_lines_whole():
    from ctr_jax._batch._grid_files import grid_blocks

    shape = (3, 4, 5)
    for block_size in (1, 4, 5, 12, 20, 45, 60, 1000):
        tiles = grid_blocks(shape, block_size)
        covered = np.zeros(shape, int)
        for tile in tiles:
            covered[tuple(slice(*r) for r in tile)] += 1
            assert np.prod([stop - start for start, stop in tile]) <= block_size
        np.testing.assert_array_equal(covered, 1)  # every element exactly once
    assert len(grid_blocks(shape, 1000)) == 1 and len(grid_blocks(shape, 12)) == 6  # runs of 2 of axis 1
    grid_blocks(shape, 20, keep_whole=2)  # lines along the last axis stay whole
    with pytest.raises(ValueError, match="would cut the lines along axis 1; put that axis last"):
        grid_blocks(shape, 12, keep_whole=1)
    with pytest.raises(ValueError, match="block_size: expected a positive"):
        grid_blocks(shape, 0)


def test_grid_axes_by_tube_name_or_component_letter_and_their_errors():
    from ctr_jax._batch._grid import grid_fields, parse_axis

    names = ("outer", "inner")
    assert parse_axis("rotation_deg[inner]", names) == parse_axis("rotation_deg[1]", names)
    assert parse_axis("rotation_deg[inner]", names).dim == "rotation_deg_1"
    assert parse_axis("tip_force[y]").dim == parse_axis("tip_force[1]").dim == "tip_force_y"
    assert parse_axis("translation[0]", names).long_name == "base translation, tube 0 (outer)"
    with pytest.raises(ValueError, match=r"'rotation_deg\[2\]': index '2' must be 0..1 or one of outer, inner"):
        parse_axis("rotation_deg[2]", names)
    with pytest.raises(ValueError, match=r"index 'w' must be 0..2 or one of x, y, z"):
        parse_axis("tip_moment[w]")
    with pytest.raises(ValueError, match="expected FIELD\\[INDEX\\] with FIELD one of"):
        parse_axis("spin[0]")
    robot = reference_robot()
    with pytest.raises(ValueError, match=r"rotation\[1\] is swept twice"):
        grid_fields(robot, {"rotation_deg[1]": [0.0], "rotation[1]": [0.0]}, None, ctr.Loads())
    dims, coords, fields = grid_fields(robot, {"rotation_deg[tube1]": [0.0, 90.0], "tip_force[z]": [1.0]}, None,
                                       ctr.Loads())
    assert dims == ["rotation_deg_1", "tip_force_z"] and fields["rotation"].shape == (2, 1, 2)
    np.testing.assert_allclose(fields["rotation"][1, 0], [0, np.pi / 2])
    np.testing.assert_allclose(fields["tip_force"][0, 0], [0, 0, 1])


def test_sharded_sweep_over_four_cpu_devices_changes_nothing():
    script = textwrap.dedent("""
        import jax, jax.numpy as jnp, numpy as np
        jax.config.update("jax_enable_x64", True)
        import ctr_jax as ctr
        assert len(jax.devices()) == 4
        tube = ctr.Tube(length=0.084, curved_length=0.084, curvature=1 / 0.060, bending_stiffness=0.0202,
                        torsional_stiffness=0.0156)
        robot = ctr.Robot(tubes=(tube, tube))
        rotation = jnp.deg2rad(jnp.stack([jnp.zeros(10), jnp.linspace(-100, 100, 10)], -1))
        joints = ctr.Joints(jnp.zeros_like(rotation), rotation)
        # the search and the test (stability="check"): sharding is tested here, the descent elsewhere
        solver = ctr.ShootingSolver(num_steps=16, stability="check")
        one = ctr.sweep(robot, joints, solver=solver, progress=False)
        four = ctr.sweep(robot, joints, solver=solver, progress=False, devices=jax.devices(), chunk_size=6)
        assert np.array_equal(np.asarray(one.converged), np.asarray(four.converged))
        assert np.max(np.abs(np.asarray(one.equilibrium.tip_position - four.equilibrium.tip_position))) < 1e-14
        # continuation: the lines are sharded
        lines = ctr.Joints(jnp.zeros((10, 3, 2)), jnp.broadcast_to(rotation[:, None, :], (10, 3, 2)))
        loads = ctr.Loads(tip_force=jnp.array([[0.0, 0.0, 0.0], [0.0, 1.0, 0.0], [1.0, 0.0, -1.0]]))
        broyden = ctr.ShootingSolver(num_steps=16, root_finder=ctr.Broyden(), stability="check")
        path_one = ctr.sweep(robot, lines, loads, solver=broyden, progress=False, continuation_axis=0)
        path_four = ctr.sweep(robot, lines, loads, solver=broyden, progress=False, continuation_axis=0,
                              devices=jax.devices())
        assert bool(np.all(path_four.converged)) and np.all(path_four.start[1:] == ctr.Start.NEIGHBOUR)
        # Broyden stops within its tolerance, not at round-off: the sharded program's different rounding
        # can shift an iteration (measured: 2e-11 m apart)
        difference = path_one.equilibrium.tip_position - path_four.equilibrium.tip_position
        assert np.max(np.abs(np.asarray(difference))) < 1e-9
        # refilling slots, sharded
        refill = ctr.sweep(robot, lines, loads, solver=broyden, progress=False, devices=jax.devices(), chunk_size=8,
                           steps_per_call=2)
        assert np.array_equal(np.asarray(refill.converged), np.asarray(path_one.converged))
        assert np.max(np.abs(np.asarray(refill.equilibrium.tip_position - path_one.equilibrium.tip_position))) < 1e-9
        print("ok")
    """)
    flags = os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=4"  # conftest's too
    env = dict(os.environ, XLA_FLAGS=flags.strip(), JAX_PLATFORMS="cpu")
    run = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr[-3000:]
    assert run.stdout.strip().endswith("ok")


def test_refilling_slots_change_nothing_but_speed():
    """Cold sweeps stop each compiled call after `steps_per_call` iterations and refill finished slots;
    the unfinished ones continue from their iterate (and Broyden Jacobian): results equal those of
    uninterrupted solves, iteration counts included (the searches that fail fail in both)."""
    robot = three_tube_robot()
    rng = np.random.default_rng(3)
    beta1 = rng.uniform(-0.03, 0.0, 24)
    beta2 = beta1 - rng.uniform(0, 0.04, 24)
    translation = np.stack([beta1, beta2, beta2 - rng.uniform(0, 0.04, 24)], 1)
    joints = ctr.Joints(jnp.asarray(translation), jnp.asarray(rng.uniform(-2.0, 2.0, (24, 3))))
    loads = ctr.Loads(tip_force=jnp.asarray(rng.normal(size=(24, 3))))
    for root_finder in (ctr.Newton(), ctr.Broyden()):
        # the search is tested here; cold_root_finder too, so that Broyden's Jacobian goes from call to call
        solver = ctr.ShootingSolver(num_steps=24, root_finder=root_finder, cold_root_finder=root_finder,
                                    stability="check")
        whole = ctr.sweep(robot, joints, loads, solver=solver, chunk_size=24, steps_per_call=100,
                          retry_with_load_steps=0, retry_from_zero_guess=False, progress=False)
        pieces = ctr.sweep(robot, joints, loads, solver=solver, chunk_size=8, steps_per_call=2,
                           retry_with_load_steps=0, retry_from_zero_guess=False, progress=False)
        steps = np.asarray(whole.equilibrium.num_newton_steps)
        assert bool(np.all(whole.valid)) and bool(np.mean(whole.converged) > 0.8)
        # a precondition (with 2 iterations per call, a slot of more than 2 continued over calls): the
        # comparison below says something only if many did; 12 of 24 is a floor, not a measured value
        assert np.sum(steps > 2) >= 12
        np.testing.assert_array_equal(pieces.converged, whole.converged)
        ok = np.asarray(whole.converged)
        np.testing.assert_array_equal(pieces.equilibrium.num_newton_steps[ok], steps[ok])
        # a search that fails wanders, and its resumed iterates need not repeat the uninterrupted ones to
        # the last bit (measured: 30 against 29 iterations for one of these 24 with Newton on one machine,
        # 29 against 25 on another CPU): it must fail in both, within the iteration limit
        assert np.all(np.asarray(pieces.equilibrium.num_newton_steps)[~ok] <= solver.max_steps)
        np.testing.assert_allclose(pieces.equilibrium.tip_position[ok], whole.equilibrium.tip_position[ok],
                                   rtol=0, atol=1e-13)


def test_equilibrium_and_sweep_save_in_the_one_dataset_layout(tmp_path):
    robot = reference_robot()
    eq = ctr.solve(robot, ctr.Joints(jnp.zeros(2), jnp.deg2rad(jnp.array([-30.0, 30.0]))), solver=SOLVER)
    data = eq.to_xarray()
    assert data["positions"].dims == ("sample", "xyz") and data["positions"].attrs["units"] == "m"
    assert data["tube_twist"].dims == ("tube",) and data["tube_twist"].attrs["units"] == "rad"
    np.testing.assert_allclose(data["tip_position"], eq.tip_position)
    assert bool(data["stable"]) == bool(eq.stable)
    data.to_netcdf(tmp_path / "equilibrium.nc")
    with xr.open_dataset(tmp_path / "equilibrium.nc") as loaded:
        xr.testing.assert_allclose(loaded.load(), data)
    rotation = jnp.deg2rad(jnp.array([[0.0, 0.0], [0.0, 45.0], [0.0, 90.0]]))
    result = ctr.sweep(robot, ctr.Joints(jnp.zeros_like(rotation), rotation), solver=SOLVER, progress=False)
    swept = result.to_xarray(dims=["case"], coords={"case": ("case", [0.0, 45.0, 90.0], {"units": "deg"})})
    assert swept["tip_position"].dims == ("case", "xyz") and swept["start"].dims == ("case",)
    np.testing.assert_array_equal(swept["valid"], True)
    np.testing.assert_allclose(swept["tip_position"].sel(case=45.0), result.equilibrium.tip_position[1])
    # the same variables as one equilibrium, with the batch dimension in front
    assert set(data.data_vars) <= set(swept.data_vars)


def test_settings_that_differ_in_what_is_done_about_instability_share_the_search_programs():
    """`stability="ensure"` and `"check"` (and `descent_nodes`) change only what happens to an unstable
    root: at stable configurations a solve or sweep with the other setting compiles none of the search
    and test programs again (`ShootingSolver.for_search`), and gives the same equilibria."""
    robot = reference_robot()
    inner = jnp.linspace(0.0, 60.0, 8)
    joints = ctr.Joints(jnp.zeros((8, 2)), jnp.deg2rad(jnp.stack([-inner, inner], -1)))
    check = dataclasses.replace(SOLVER, stability="check")
    first = ctr.sweep(robot, joints, solver=check)
    single = ctr.solve(robot, ctr.Joints(joints.translation[3], joints.rotation[3]), solver=check)
    compiled = []

    def listener(event, duration, **kw):
        if event == "/jax/core/compile/jaxpr_trace_duration" or event.endswith("backend_compile_duration"):
            compiled.append(kw.get("fun_name", ""))

    jax.monitoring.register_event_duration_secs_listener(listener)
    try:
        other = dataclasses.replace(SOLVER, descent_nodes=9)  # "ensure", the default
        again = ctr.sweep(robot, joints, solver=other)
        single_again = ctr.solve(robot, ctr.Joints(joints.translation[3], joints.rotation[3]), solver=other)
    finally:
        jax.monitoring.unregister_event_duration_listener(listener)
    assert bool(np.all(first.stable)) and bool(single.stable)  # nothing to stabilise: the premise
    searches = [name for name in compiled if any(p in name for p in ("_solve_search", "_margin_batch", "_solve_slots"))]
    assert searches == [], searches
    np.testing.assert_array_equal(np.asarray(again.equilibrium.tip_position),
                                  np.asarray(first.equilibrium.tip_position))
    np.testing.assert_array_equal(np.asarray(single_again.tip_position), np.asarray(single.tip_position))


def test_the_sweep_programs_carry_no_run_time_checks():
    """The sweep checks every element before solving (`valid`), so its compiled programs carry no
    `eqx.error_if` host callbacks (which would keep them out of JAX's persistent compilation cache)."""
    from ctr_jax._batch import _sweep

    robot = reference_robot()
    joints = ctr.Joints(jnp.zeros((2, 2)), jnp.zeros((2, 2)))
    loads = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (2,) + jnp.shape(x)), ctr.Loads())
    unknowns = jnp.zeros((2, 4))
    programs = {
        "_solve_batch": _sweep._solve_batch.lower(robot, joints, loads, SOLVER, "tip"),
        "_descent_batch": _sweep._descent_batch.lower(robot, joints, loads, SOLVER, unknowns, jnp.ones(2, bool)),
        "_solve_slots": _sweep._solve_slots.lower(robot, joints, loads, SOLVER, "tip", unknowns,
                                                  jnp.full((2, 4, 4), jnp.nan), jnp.full(2, 8), jnp.ones(2)),
        "_margin_batch": _sweep._margin_batch.lower(robot, joints, loads, SOLVER, unknowns, jnp.ones(2, bool)),
        "_energy_batch": _sweep._energy_batch.lower(robot, joints, loads, SOLVER, unknowns),
    }
    for name, lowered in programs.items():
        assert "callback" not in lowered.as_text(), name
    # a traced ctr.solve keeps its checks, as one eqx.error_if for all the rules (two callbacks: the
    # raise and equinox's TPU fallback), not one per rule
    traced = jax.jit(lambda j: ctr.solve(robot, j, solver=SOLVER).tip_position).lower(
        ctr.Joints(jnp.zeros(2), jnp.zeros(2))).as_text()
    assert traced.count("callback") == 2
