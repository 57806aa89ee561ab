"""Physical and interface tests of the MuJoCo swimmer (sim/)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import mujoco
import numpy as np
import pytest

from sim import CommandError, ConfigError, SimulationDivergedError, hydro_plugin, run_episode
from sim.hydro import FLIPPERS, HydroParams
from sim.plc import PLC_HIGH, PLC_LOW, commands_from_mapping, plc_command_space
from sim.robots import TARGET_PROFILES, make_source_robot, make_target_robot
from sim.sensors import (
    BODY_STATE,
    VELOCITY_NAMES,
    SensorConfig,
    euler_to_quat,
    quat_to_euler,
    swimmer_state_space,
)
from sim.steady import mean_thrust, reference_thrust, steady_surge_speed
from sim.swimmer import MODEL_DIR, SwimmerConfig, SwimmerRobot, mass_layout, plugin_parameters, step_batch

QUIET = SensorConfig(
    orientation_noise=0, gyro_noise=0, depth_noise=0, encoder_noise=0, gyro_bias_std=0, gyro_bias_walk=0,
    attitude_error_std=0, yaw_drift=0,
)
STILL = SwimmerConfig(initial_attitude_std=0.0, initial_rate_std=0.0)
ALL_SIX = SwimmerConfig(active_flippers=FLIPPERS, initial_attitude_std=0.0, initial_rate_std=0.0)


def quiet_robot(config: SwimmerConfig = STILL, **hydro: float) -> SwimmerRobot:
    return SwimmerRobot(HydroParams().replace(**hydro), QUIET, config)


def swim(robot: SwimmerRobot, command: np.ndarray, seconds: int, **reset_kwargs) -> np.ndarray:
    """Hold ``command`` for ``seconds`` periods; returns the `seconds+1 x 7` observed states."""
    states = [robot.reset(0, **reset_kwargs)]
    for _ in range(seconds):
        states.append(robot.step(command))
    return np.array(states)


def pair(left: tuple[float, ...], right: tuple[float, ...]) -> np.ndarray:
    return np.array([*left, *right], dtype=float)


# ------------------------------------------------------------------------------------------ model files
def test_model_folder_has_robot_scene_plugin_and_readme():
    for name in ("aqua.xml", "scene.xml", "README.md", "hydrodynamics.c"):
        assert (MODEL_DIR / name).is_file(), name


@pytest.mark.parametrize("scene", sorted(MODEL_DIR.glob("scene*.xml")), ids=lambda p: Path(p).name)
def test_scene_steps_under_random_control_without_warnings(scene):
    hydro_plugin.load()
    model = mujoco.MjModel.from_xml_path(str(scene))
    data = mujoco.MjData(model)
    data.qpos[2] = -2.0
    rng = np.random.default_rng(0)
    gain = -model.actuator_biasprm[:, 1]  # the servos' kp: ctrl is kp times a target angle (plus feedforward)
    for _ in range(1000):
        data.ctrl[:] = gain * rng.uniform(-1.0, 1.0, size=model.nu)
        mujoco.mj_step(model, data)
    assert np.all(np.isfinite(data.qpos))
    assert all(w.number == 0 for w in data.warning), [w.number for w in data.warning]


def test_the_robot_file_holds_the_default_plugin_parameters():
    # aqua.xml loads on its own as the source robot with six active flippers
    model = mujoco.MjModel.from_xml_path(str(MODEL_DIR / "scene.xml"))
    config = SwimmerConfig(active_flippers=FLIPPERS)
    expected = plugin_parameters(HydroParams(), mass_layout(HydroParams(), config))
    np.testing.assert_allclose(model.numeric(hydro_plugin.NUMERIC_NAME).data, expected, rtol=1e-9,
                               err_msg="stale: python -c 'import sim.swimmer as s; s.write_model_defaults()'")
    assert model.opt.density == 0  # the water is the plugin, not MuJoCo's fluid model


def test_built_model_has_only_active_flipper_joints_and_the_stated_mass():
    robot = quiet_robot()
    joints = {robot.model.joint(i).name for i in range(robot.model.njnt)}
    assert joints == {"root", "back_left", "back_right"}
    assert robot.model.body_subtreemass[robot.model.body("aqua").id] == pytest.approx(16.4 + 6 * 0.065)
    assert robot.model.nplugin == 1


def test_ballast_gives_the_stated_righting_moment_and_displaced_weight():
    hydro = HydroParams()
    layout = mass_layout(hydro)
    weight = layout.total_mass * 9.81
    buoyancy = layout.hull_volume * hydro.water_density * 9.81 + 6 * layout.plate_buoyancy
    assert buoyancy == pytest.approx(weight + hydro.net_buoyancy)
    # neutral flippers: the righting moment comes from the hull's own centre of gravity
    assert layout.hull_com[2] * layout.hull_mass * 9.81 == pytest.approx(-weight * hydro.buoyancy_height)


# ------------------------------------------------------------------------------------------ physics
def test_at_rest_holds_depth_and_attitude():
    robot = quiet_robot()
    states = swim(robot, np.zeros(8), 20)
    assert np.max(np.abs(states[:, 6] - 2.0)) < 0.02  # depth, m
    assert np.max(np.abs(states[:, 3:6])) < 0.01  # roll, pitch, yaw, rad
    assert np.linalg.norm(robot.true_position()[:2]) < 0.01


def test_symmetric_flapping_speed_grows_with_flap_speed_and_matches_the_thrust_drag_balance():
    commands = [(0.2, 1.0), (0.4, 1.5), (0.5, 2.5), (0.8, 2.5), (1.0, 3.5)]  # A f = 0.2 ... 3.5
    speeds = []
    for amp, freq in commands:
        robot = quiet_robot()
        states = swim(robot, pair((amp, freq, 0, 0), (amp, freq, 0, 0)), 30)
        speed = robot.true_velocity()[0]
        balance = steady_surge_speed(robot.hydro, robot.flippers, amp, freq)
        assert speed == pytest.approx(balance, rel=0.15), (amp, freq)
        assert np.max(np.abs(states[:, 4])) < np.radians(5), (amp, freq)  # pitch
        assert np.max(np.abs(states[:, 6] - 2.0)) < 0.1, (amp, freq)  # depth
        assert np.max(np.abs(states[:, [3, 5]])) < 0.01, (amp, freq)  # roll, yaw
        speeds.append(speed)
    assert np.all(np.diff(speeds) > 0), speeds


def test_six_flippers_reach_the_reference_plausibility_speed():
    # reference section 2: about 0.4 m/s from a quick model with the same thrust and drag
    robot = quiet_robot(ALL_SIX)
    command = np.tile([0.5, 2.5, 0, 0], 6)
    robot.reset(0)
    speeds = []
    for _ in range(30):
        robot.step(command)
        speeds.append(robot.true_velocity()[0])
    assert speeds[-1] == pytest.approx(0.4, rel=0.25)
    assert abs(speeds[-1] - speeds[-3]) < 0.01  # steady


def test_cycle_average_thrust_is_the_reference_model_at_zero_inflow():
    hydro = HydroParams()
    for amp, freq in ((0.5, 2.5), (1.0, 3.5), (0.3, 1.0)):
        expected = reference_thrust(amp, freq)
        assert mean_thrust(hydro, "back_left", amp, freq) == pytest.approx(expected, rel=0.01)
    assert reference_thrust(0.5, 2.5) == pytest.approx(0.41, abs=0.01)  # reference: 0.41 N at 0.5 rad, 2.5 Hz
    # and it falls with inflow, to nothing at the advance-ratio limit
    slower = [mean_thrust(hydro, "back_left", 0.5, 2.5, u) for u in (0.0, 0.2, 0.5, 5.0)]
    assert slower[0] > slower[1] > slower[2] > slower[3] == 0.0


EXTREMES = [(np.pi / 2, np.pi / 2), (-np.pi / 2, -np.pi / 2), (np.pi / 2, -np.pi / 2)]


@pytest.mark.parametrize("offsets", EXTREMES, ids=["both down", "both up", "opposite"])
def test_flippers_held_at_their_extreme_offsets_leave_the_trim_level(offsets):
    robot = quiet_robot()
    states = swim(robot, pair((0, 0, 0, offsets[0]), (0, 0, 0, offsets[1])), 60)
    # the paddle stroke of moving them there disturbs the body; it settles back level
    assert np.max(np.abs(states[-10:, 4])) < np.radians(5)  # pitch
    assert np.max(np.abs(states[-10:, 3])) < np.radians(5)  # roll


def test_munk_moment_is_the_analytic_fossen_moment():
    # a body translating at (u, 0, w) in its own frame, not rotating: the added-mass moment about y is
    # (m_heave - m_surge) u w (Fossen 2011); isolate it by switching the Coriolis terms off
    u, w = 0.2, 0.05
    torques = []
    for coriolis in (1.0, 0.0):
        robot = quiet_robot(added_mass_coriolis=coriolis)
        robot.reset(0)
        data = robot.data
        d = robot._idx.root_dof
        data.qvel[d : d + 3] = [u, 0.0, w]  # world = body at reset (level, yaw 0)
        mujoco.mj_forward(robot.model, data)
        torques.append(data.qfrc_passive[d + 4])  # pitch, body frame
    hydro = robot.hydro
    expected = (hydro.added_mass_heave - hydro.added_mass_surge) * u * w
    assert torques[0] - torques[1] == pytest.approx(expected, rel=0.05)
    assert expected > 0.2  # the figure: about 0.25 N m


def test_a_buoyant_robot_rises_to_the_surface_and_floats_there():
    robot = quiet_robot(net_buoyancy=3.0)
    robot.reset(0)
    depths = []
    for _ in range(120):
        robot.step(np.zeros(8))
        depths.append(-robot.true_position()[2])
    height = 0.06  # half the hull's height
    assert min(depths) > -height  # never out of the water
    assert abs(depths[-1]) < height  # breaching: floating with part of the hull above the surface
    assert np.std(depths[-10:]) < 0.005  # at rest there


def test_servo_steps_without_overshoot_and_keeps_its_speed_limit():
    robot = quiet_robot()
    q = 1 + robot._idx.flipper_qpos[0]
    v = 1 + robot.model.nq + robot._idx.flipper_dof[0]
    robot.reset(0)
    robot.step(pair((0, 0, 0, 0.5), (0, 0, 0, 0.5)))
    angle = robot.last_period_states[:, q]
    assert (angle.max() - 0.5) / 0.5 < 0.10  # step overshoot
    assert abs(angle[-1] - 0.5) < 0.01
    limit = robot.hydro.servo_speed_limit
    robot.step(pair((0, 0, 0, -1.5), (0, 0, 0, 1.5)))  # a 2 rad step: the limit binds
    assert np.abs(robot.last_period_states[:, v]).max() <= 1.02 * limit
    assert np.abs(robot.last_period_states[:, v]).max() > 0.9 * limit
    rng = np.random.default_rng(3)
    for _ in range(10):  # random commands: no jump, whatever the change
        robot.step(robot.command_space.sample(rng))
        assert np.abs(robot.last_period_states[:, v]).max() <= 1.02 * limit


@pytest.mark.parametrize("frequency", [1.0, 2.5, 3.5])
def test_servo_tracks_the_plc_target_at_full_amplitude(frequency):
    robot = quiet_robot()
    q = 1 + robot._idx.flipper_qpos[0]
    command = pair((1.0, frequency, 0, 0), (1.0, frequency, 0, 0))
    robot.reset(0)
    robot.step(command)
    phase = robot._phase.copy()
    robot.step(command)
    times = robot._times + robot.config.timestep  # states[i] is after physics step i
    target = np.sin(phase[0] + 2 * np.pi * frequency * times)
    assert np.abs(robot.last_period_states[:, q] - target).max() < 0.05


def test_a_held_command_flaps_as_one_sinusoid_across_periods():
    robot = quiet_robot()
    q = 1 + robot._idx.flipper_qpos[0]
    command = pair((0.6, 1.3, 0.4, 0.2), (0.6, 1.3, 0.4, 0.2))  # 1.3 cycles per period
    robot.reset(0)
    robot.step(command)
    angles = []
    for _ in range(3):
        robot.step(command)
        angles.append(robot.last_period_states[:, q])
    angles = np.concatenate(angles)
    t = 1.0 + (np.arange(len(angles)) + 1) * robot.config.timestep
    target = 0.6 * np.sin(2 * np.pi * 1.3 * t + 0.4) + 0.2
    assert np.abs(angles - target).max() < 0.02
    # the oscillator phases are the state's last entries: 2 pi f per second, unwrapped
    np.testing.assert_allclose(robot._obs[-2:], 2 * np.pi * 1.3 * 4)


def test_amplitude_asymmetry_yaws_toward_the_weaker_side():
    # Left flipper stronger: the left side is pushed forward, the nose turns right (yaw decreases,
    # z up); the weaker flipper is on the right.
    robot = quiet_robot()
    states = swim(robot, pair((0.9, 2.5, 0, 0), (0.3, 2.5, 0, 0)), 5)
    assert states[-1, 5] < -0.3
    mirrored = swim(robot, pair((0.3, 2.5, 0, 0), (0.9, 2.5, 0, 0)), 5)
    assert mirrored[-1, 5] == pytest.approx(-states[-1, 5], rel=0.05)


def test_opposite_offsets_roll_it():
    # Left offset down (thrust up on the left), right offset up: left side rises = positive roll about x.
    robot = quiet_robot()
    states = swim(robot, pair((1.0, 3.0, 0, 1.2), (1.0, 3.0, 0, -1.2)), 5)
    assert states[-1, 3] > 0.3
    mirrored = swim(robot, pair((1.0, 3.0, 0, -1.2), (1.0, 3.0, 0, 1.2)), 5)
    assert mirrored[-1, 3] < -0.3


def test_thirty_degree_roll_recovers():
    robot = quiet_robot()
    states = swim(robot, np.zeros(8), 30, attitude=(np.radians(30), 0.0))
    assert states[0, 3] == pytest.approx(np.radians(30), abs=1e-6)
    assert abs(states[-1, 3]) < np.radians(5)
    assert np.max(np.abs(states[-5:, 3])) < np.radians(8)


def test_u_turn_is_reachable_with_a_constant_two_flipper_command():
    robot = quiet_robot()
    states = swim(robot, pair((1.0, 3.5, 0, 0), (0.0, 0.0, 0, 0)), 20)
    assert states[:, 5].min() <= -np.pi  # through 180 degrees of yaw (unwrapped)


def test_flippers_track_the_plc_target():
    robot = quiet_robot()
    robot.reset(0)
    command = pair((0.6, 1.0, 0.3, 0.2), (0.4, 1.5, -0.5, -0.1))
    robot.step(command)
    robot.step(command)  # encoder read at the end of the second period: 2 s of oscillator phase
    for i, flipper in enumerate(("back_left", "back_right")):
        amp, freq, phase, offset = command[4 * i : 4 * i + 4]
        target = amp * np.sin(2 * np.pi * freq * (2.0 - robot.config.timestep) + phase) + offset
        assert robot.sensors()[f"{flipper}_encoder"] == pytest.approx(target, abs=0.05)


def test_sensor_latency_delays_the_observation():
    fast = quiet_robot()
    slow = SwimmerRobot(HydroParams(), dataclasses.replace(QUIET, latency=0.05), STILL)
    command = pair((1.0, 3.5, 0, 0), (0.0, 0.0, 0, 0))
    a, b = swim(fast, command, 3), swim(slow, command, 3)
    assert abs(b[-1, 5]) < abs(a[-1, 5])  # the delayed yaw lags behind
    assert b[-1, 5] == pytest.approx(a[-1, 5], abs=0.1)


def test_sensor_noise_has_the_configured_size():
    robot = SwimmerRobot(config=STILL)
    robot.reset(0)
    errors = []
    for _ in range(40):
        robot.step(np.zeros(8))
        errors.append(robot.sensors()["depth"] + robot.true_position()[2])
    assert 0.005 < np.std(errors) < 0.02


def test_gyro_bias_and_attitude_drift_are_slow_errors_of_the_readings():
    sensors = dataclasses.replace(QUIET, gyro_bias_std=0.01, gyro_bias_walk=0.001, yaw_drift=0.01)
    robot = SwimmerRobot(HydroParams(), sensors, STILL)
    biases, yaw_errors = [], []
    for seed in range(20):
        robot.reset(seed)
        readings = [robot.step(np.zeros(8)) for _ in range(30)]
        biases.append(readings[0][2])  # the yaw rate of a robot at rest: its gyro's bias
        yaw_errors.append(readings[-1][5] - robot.true_attitude()[2])
        assert abs(readings[-1][2] - readings[0][2]) > 0  # the bias walks
    assert 0.005 < np.std(biases) < 0.02  # drawn per episode with gyro_bias_std
    assert 0.03 < np.std(yaw_errors) < 0.1  # yaw_drift 0.01 rad/sqrt(s) over 30 s: about 0.055 rad
    mean, cov = robot.initial_state_distribution()
    assert cov[0, 0] == pytest.approx(0.01**2 + robot.config.initial_rate_std**2)


# ------------------------------------------------------------------------------------------ interface
def test_same_seed_same_trajectory_and_different_seeds_differ():
    rng = np.random.default_rng(1)
    robot = make_source_robot()
    commands = [robot.command_space.sample(rng) for _ in range(4)]
    runs = []
    for seed in (3, 3, 4):
        x = [robot.reset(seed)]
        x += [robot.step(u) for u in commands]
        runs.append(np.array(x))
    np.testing.assert_array_equal(runs[0], runs[1])
    assert not np.allclose(runs[0], runs[2])


def test_state_vector_is_defined_once_and_observations_are_finite_and_vary():
    robot = make_source_robot()
    episode = run_episode(robot, lambda x, t: robot.command_space.sample(np.random.default_rng(t)), 4, seed=0)
    readings = BODY_STATE.names + ("back_left_encoder", "back_right_encoder")
    names = readings + ("back_left_phase", "back_right_phase")
    assert robot.state_space == swimmer_state_space(("back_left", "back_right"))
    assert robot.state_space.names == names
    assert episode.states.shape == (5, 11)
    assert robot.state_space.angle_indices == (3, 4, 5, 9, 10)  # the oscillator phases are angles
    assert np.all(np.isfinite(episode.states))
    assert np.all(np.std(episode.states, axis=0) > 0)
    assert set(episode.sensors[-1]) >= {"back_left_encoder", "back_right_encoder", "yaw", "depth"}
    # the state's encoder entries are the encoder readings, and every reading entry is in the sensors
    last = episode.sensors[-1]
    np.testing.assert_array_equal(episode.states[-1, :9], [last[n] for n in readings])


def test_encoder_entries_follow_the_servo_and_can_be_left_out():
    u = np.array([0.6, 1.25, 0.4, 0.3, 0.0, 0.0, 0.0, -0.5])  # left flapping, right held at -0.5 rad
    full = make_source_robot()
    body = make_source_robot(config=SwimmerConfig(encoders_in_state=False, phases_in_state=False))
    assert body.state_space is BODY_STATE
    runs = []
    for robot in (full, body):
        x = [robot.reset(7)] + [robot.step(u) for _ in range(3)]
        runs.append(np.array(x))
    # the body entries do not depend on whether the encoders are in the state (same noise stream)
    np.testing.assert_array_equal(runs[0][:, :7], runs[1])
    # at the end of period k the flipper is near the PLC target A sin(2 pi f k + phi) + b
    left, right = runs[0][1:, 7], runs[0][1:, 8]
    target = 0.6 * np.sin(2 * np.pi * 1.25 * np.arange(1, 4) + 0.4) + 0.3
    assert np.all(np.abs(left - target) < 0.05), (left, target)
    assert np.all(np.abs(right + 0.5) < 0.05), right
    mean, cov = full.initial_state_distribution()
    assert mean.shape == (11,) and cov.shape == (11, 11)
    np.testing.assert_allclose(np.diag(cov)[7:9], SensorConfig().encoder_noise ** 2)
    np.testing.assert_array_equal(np.diag(cov)[9:], 0.0)  # the phases start at 0, exactly


def test_velocity_log_reads_the_body_velocity_and_leaves_the_other_entries_alone():
    u = np.array([0.8, 2.0, 0.0, 0.0, 0.8, 2.0, 0.0, 0.0])  # both flapping: the body gathers speed
    paper = make_source_robot()
    dvl = make_source_robot(velocity_in_state=True)
    assert dvl.state_space.names == paper.state_space.names + VELOCITY_NAMES
    assert dvl.state_space.units[-3:] == ("m/s",) * 3 and dvl.state_space.angle_indices == (3, 4, 5, 9, 10)
    runs = []
    for robot in (paper, dvl):
        runs.append(np.array([robot.reset(4)] + [robot.step(u) for _ in range(4)]))
    # the paper's entries are the same with or without the velocity log (its noise has its own stream)
    np.testing.assert_array_equal(runs[0], runs[1][:, :11])
    assert runs[1][-1, 11] > 0.05 and abs(runs[1][-1, 12]) < 0.05  # forward, not sideways
    assert set(VELOCITY_NAMES) <= set(dvl.sensors()) and not set(VELOCITY_NAMES) & set(paper.sensors())
    # without noise the reading is the body-frame velocity (one 1 ms physics step old)
    quiet = make_source_robot(velocity_in_state=True, sensor_overrides={"velocity_noise": 0.0})
    quiet.reset(4)
    for _ in range(3):
        x = quiet.step(u)
        np.testing.assert_allclose(x[11:], quiet.true_velocity(), atol=2e-3)
    assert np.abs(x[11:] - quiet.true_velocity()).max() > 0  # a reading, not the state itself
    mean, cov = dvl.initial_state_distribution()
    assert mean.shape == (14,) and np.all(mean[11:] == 0)
    np.testing.assert_allclose(np.diag(cov)[11:], SensorConfig().velocity_noise ** 2)
    body_dvl = make_source_robot(encoders_in_state=False, phases_in_state=False, velocity_in_state=True)
    assert body_dvl.state_space.names == BODY_STATE.names + VELOCITY_NAMES
    assert body_dvl.reset(4).shape == (10,) and body_dvl.initial_state_distribution()[0].shape == (10,)
    with pytest.raises(ConfigError, match="velocity_noise"):
        SensorConfig(velocity_noise=-0.1)


def test_step_batch_equals_individual_steps():
    robots = [make_source_robot(), make_target_robot("real"), make_source_robot()]
    singles = [make_source_robot(), make_target_robot("real"), make_source_robot()]
    rng = np.random.default_rng(5)
    for r, s, seed in zip(robots, singles, (0, 1, 2), strict=True):
        r.reset(seed)
        s.reset(seed)
    for _ in range(3):
        commands = [robots[0].command_space.sample(rng) for _ in robots]
        batched = step_batch(robots, commands)
        single = [s.step(u) for s, u in zip(singles, commands, strict=True)]
        for a, b in zip(batched, single, strict=True):
            np.testing.assert_allclose(a, b, atol=1e-10)


def test_every_target_profile_builds_and_the_default_differs_from_the_source():
    command = pair((0.8, 2.5, 0, 0.4), (0.5, 2.0, 0, -0.3))
    source = swim(quiet_robot(), command, 12)
    for name in TARGET_PROFILES:
        target = make_target_robot(
            name,
            sensor_overrides=dict(orientation_noise=0, gyro_noise=0, depth_noise=0, gyro_bias_std=0,
                                  gyro_bias_walk=0, attitude_error_std=0, yaw_drift=0),
            initial_attitude_std=0.0,
            initial_rate_std=0.0,
        )
        states = swim(target, command, 12)
        assert np.all(np.isfinite(states))
        gap = np.max(np.abs(states[:, 3:6] - source[:, 3:6]))
        if name == "identical":
            assert gap < 1e-9
        if name == "real":
            assert gap > 0.3  # radians: naive transfer must visibly suffer


def test_the_real_profile_differs_in_structure_and_the_parametric_one_only_in_values():
    from sim.robots import STRUCTURAL_ENTRIES, describe_profile, profile_entries

    assert not set(profile_entries("parametric")) & STRUCTURAL_ENTRIES
    assert len(set(profile_entries("real")) & STRUCTURAL_ENTRIES) >= 6
    assert profile_entries("identical") == {}
    text = describe_profile("real")
    for entry in profile_entries("real"):
        assert entry in text  # the description lists exactly what differs


def test_snapshot_restores_the_robot_and_moves_to_another_profile():
    robot, other = make_source_robot(), make_target_robot("identical")
    rng = np.random.default_rng(2)
    robot.reset(1)
    for _ in range(3):
        robot.step(robot.command_space.sample(rng))
    snap = robot.snapshot()
    u = robot.command_space.sample(rng)
    robot.step(u)
    first = robot.true_state()
    robot.restore(snap)
    robot.step(u)
    np.testing.assert_array_equal(robot.true_state(), first)
    other.reset(0)
    other.restore(snap)
    other.step(u)
    np.testing.assert_allclose(other.true_state(), first, atol=1e-12)
    with pytest.raises(ConfigError, match="active flippers"):
        make_source_robot(active_flippers=FLIPPERS).restore(snap)


def test_euler_round_trip():
    for angles in [(0.3, -0.2, 2.5), (-2.0, 0.5, -1.0)]:
        np.testing.assert_allclose(quat_to_euler(euler_to_quat(*angles)), angles, atol=1e-12)


def test_both_integrators_converge_to_the_fine_step_solution():
    # Euler (the default) and implicitfast at the 1 ms step against Euler at a quarter of the step.
    command = pair((0.8, 2.5, 0, 0.3), (0.4, 2.5, 0, -0.3))
    still = dict(initial_attitude_std=0, initial_rate_std=0)
    fine = swim(quiet_robot(SwimmerConfig(timestep=0.00025, **still)), command, 5)
    for integrator in ("euler", "implicitfast"):
        coarse = swim(quiet_robot(SwimmerConfig(integrator=integrator, **still)), command, 5)
        np.testing.assert_allclose(coarse, fine, atol=0.03, err_msg=integrator)


# ------------------------------------------------------------------------------------------ bad input
@pytest.mark.parametrize(
    ("command", "fragment"),
    [
        (pair((np.nan, 2, 0, 0), (0, 0, 0, 0)), "back_left.amplitude"),
        (pair((0.5, 2, 0, 0), (0.5, 9.0, 0, 0)), "back_right.frequency"),
        (pair((0.5, 2, 0, 3.0), (0.5, 2.0, 0, 0)), "back_left.offset"),
        (pair((0.5, 2, np.inf, 0), (0.5, 2.0, 0, 0)), "back_left.phase"),
        (np.zeros(5), "shape"),
    ],
)
def test_invalid_commands_are_rejected_naming_flipper_and_field(command, fragment):
    robot = quiet_robot()
    robot.reset(0)
    with pytest.raises(CommandError, match=fragment.replace(".", r"\.")):
        robot.step(command)


def test_unknown_flipper_and_profile_and_params_are_clear_errors():
    with pytest.raises(CommandError, match="unknown flipper.*valid: front_left"):
        SwimmerConfig(active_flippers=("back_left", "tail"))
    with pytest.raises(CommandError, match="inactive or unknown"):
        commands_from_mapping(
            ("back_left", "back_right"), {"back_left": (0, 0, 0, 0), "front_left": (0, 0, 0, 0)}
        )
    with pytest.raises(ConfigError, match="unknown target profile 'pool'.*valid: real"):
        make_target_robot("pool")
    with pytest.raises(ConfigError, match="unknown HydroParams entry.*valid"):
        HydroParams().replace(thrust_gian=0.3)
    with pytest.raises(ConfigError, match=r"thrust_gain = 5 .*outside.*\[0.1, 2\]"):
        HydroParams().replace(thrust_gain=5.0)
    with pytest.raises(ConfigError, match="not a whole number of physics steps"):
        SwimmerConfig(control_period=0.0015)
    with pytest.raises(ConfigError, match="latency"):
        SwimmerRobot(sensors=SensorConfig(latency=2.0))
    with pytest.raises(ConfigError, match="attitude_error_time"):
        SensorConfig(attitude_error_time=0.0)


def test_a_diverging_simulation_names_the_step_and_the_command():
    robot = quiet_robot()
    robot.reset(0)
    robot.step(np.zeros(8))
    robot.model.numeric(hydro_plugin.NUMERIC_NAME).data[hydro_plugin.INDEX["volume"]] = 1e306  # broken water
    command = pair((0.5, 2.0, 0, 0), (0.5, 2.0, 0, 0))
    message = r"t = 1\.001 s \(period 1, step 0\) under command \[0\.5, 2\.0"
    with pytest.raises(SimulationDivergedError, match=message):
        robot.step(command)


def test_every_parameter_range_leaves_calibration_room_on_both_sides_of_its_default():
    at_a_physical_bound = {"gust_std"}  # a standard deviation of 0: no gusts
    for row in HydroParams.spec():
        assert row["unit"] and row["description"], row["name"]
        if row["name"] in at_a_physical_bound:
            assert row["default"] == row["low"] == 0.0
            continue
        span = row["high"] - row["low"]
        assert row["low"] + 0.05 * span <= row["default"] <= row["high"] - 0.05 * span, row


def test_command_bounds_are_named_and_documented():
    space = quiet_robot().command_space
    assert space.names[:4] == (
        "back_left.amplitude",
        "back_left.frequency",
        "back_left.phase",
        "back_left.offset",
    )
    np.testing.assert_array_equal(space.low[:4], PLC_LOW)
    np.testing.assert_array_equal(space.high[:4], PLC_HIGH)


def test_fast_corkscrew_rate_is_reachable_with_two_flippers():
    from sim.tasks import FAST_ROLL_RATE

    robot = quiet_robot()
    states = swim(robot, pair((1.0, 3.5, 0, np.pi / 2), (1.0, 3.5, 0, -np.pi / 2)), 20)
    mean_rate = (states[-1, 3] - states[10, 3]) / 10.0  # unwrapped roll over the last 10 s
    assert mean_rate >= FAST_ROLL_RATE


def test_gymnasium_wrapper_drives_the_swimmer():
    from gymnasium.utils.env_checker import check_env

    from sim.gym_env import SwimmerEnv
    from sim.tasks import get_task

    env = SwimmerEnv(make_source_robot(), get_task("u_turn"), horizon=3)
    check_env(env, skip_render_check=True)
    obs, _ = env.reset(seed=0)
    obs, reward, terminated, truncated, _ = env.step(env.action_space.sample())
    assert obs.shape == (11,) and -1.0 <= reward <= 0.0 and not terminated and not truncated


def test_without_a_compiler_the_plugin_says_how_to_get_one(monkeypatch):
    monkeypatch.setattr(hydro_plugin, "compiler", lambda: None)
    with pytest.raises(ConfigError, match="needs a C compiler.*apt-get install gcc"):
        hydro_plugin.build(force=True)


def test_the_swimmers_commands_pair_each_flippers_amplitude_and_frequency():
    space = plc_command_space(["back_left", "back_right"])
    assert space.binary_groups == (("back_left.amplitude", "back_left.frequency"),
                                   ("back_right.amplitude", "back_right.frequency"))
    rng = np.random.default_rng(0)
    draws = np.array([space.sample(rng, "grouped_binary") for _ in range(400)])
    pushing = draws[:, [0, 4]] == space.high[[0, 4]]
    np.testing.assert_array_equal(pushing, draws[:, [1, 5]] == space.high[[1, 5]])
    both = np.all(pushing, axis=1).mean()  # both flippers flap: 1/4 of draws (binary: 1/16)
    assert abs(both - 0.25) < 0.1  # 4.6 sd of 400 draws
