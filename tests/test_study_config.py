"""The study YAML: every shipped study loads; bad input fails naming file, line, field and valid values."""

from __future__ import annotations

from pathlib import Path

import pytest

from sim.errors import ConfigError
from transfer.study import PAPER_SETUPS, load_study, parse_override, plan_units, study_from_yaml

STUDIES = sorted((Path(__file__).resolve().parents[1] / "studies").glob("*.yaml"))


@pytest.mark.parametrize("path", STUDIES, ids=[p.stem for p in STUDIES])
def test_every_shipped_study_loads(path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # the shipped studies are run from the repository root (a calibration file is read from the cwd)
    monkeypatch.chdir(path.parents[1])
    study = load_study(path)
    units = plan_units(study)
    assert units, "a study must have work"
    # resolved YAML loads back to the same study (and hash)
    again = study_from_yaml(study.to_yaml())
    assert again == study and again.hash() == study.hash()
    # dependencies come before their users
    seen: set[str] = set()
    for unit in units:
        assert set(unit.deps) <= seen, unit.id
        seen.add(unit.id)


def test_table1_is_the_papers_protocol() -> None:
    study = load_study(STUDIES[0].parent / "table1.yaml")
    assert study.tasks == (1, 3, 4, 6)
    assert [(s.experience, s.policy) for s in study.setups] == list(PAPER_SETUPS)
    assert len(study.seeds) >= 5  # issue 18: enough seeds for a paired difference
    assert study.robot.active_flippers == ("back_left", "back_right")
    assert study.robot.command_period == 1.0
    assert study.learning.bootstrap_episodes == 5
    assert study.learning.target_iterations == 10 and study.learning.sim_iterations == 10
    assert study.target.profile == "real"


def test_table1_learns_with_the_seven_tasks_learner(monkeypatch: pytest.MonkeyPatch) -> None:
    """Table I (and the study beyond it) uses the learner chosen on the seven tasks, so a row compares
    transfer, not learner settings; and none of its seeds is one that learner was tuned on (0-3, 16-19)."""
    monkeypatch.chdir(STUDIES[0].parents[1])  # beyond_table1 names its calibration file from the root
    seven = load_study(STUDIES[0].parent / "seven_tasks.yaml")
    for name in ("table1.yaml", "beyond_table1.yaml"):
        study = load_study(STUDIES[0].parent / name)
        assert study.learning == seven.learning, name
        assert study.robot.active_flippers == seven.robot.active_flippers, name
        assert not set(study.seeds) & {0, 1, 2, 3, 16, 17, 18, 19}, name


def test_the_parametric_upper_bound_differs_from_beyond_table1_in_its_target_only(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """studies/beyond_table1_parametric.yaml is the beyond-Table-I study on the `parametric` target, whose
    calibration fits every HydroParams entry that profile changes (so it can be exact), on fewer seeds."""
    from sim.robots import TARGET_PROFILES

    monkeypatch.chdir(STUDIES[0].parents[1])
    beyond = load_study(STUDIES[0].parent / "beyond_table1.yaml")
    bound = load_study(STUDIES[0].parent / "beyond_table1_parametric.yaml")
    assert bound.target.profile == "parametric"
    assert (bound.tasks, bound.setups, bound.learning, bound.robot) == (
        beyond.tasks, beyond.setups, beyond.learning, beyond.robot)
    assert set(bound.seeds) <= set(beyond.seeds) and len(bound.seeds) >= 3
    profile = TARGET_PROFILES["parametric"]
    assert set(bound.calibration.parameters) == set(profile.hydro)
    assert not profile.sensors  # nothing but HydroParams differs, so the fit can be exact


def test_defaults_and_short_forms() -> None:
    study = study_from_yaml("tasks: [u_turn, 6]\nseeds: 2\nsetups: [1, SIM-ALL/SIM-FROM-SIM]")
    assert study.tasks == (1, 6)
    assert study.seeds == (0, 1)
    assert [s.name for s in study.setups] == ["REAL-RAND/RAND", "SIM-ALL/SIM-FROM-SIM"]
    assert study.target.profile is not None  # the default profile is written out
    default = study_from_yaml("{}")
    assert [(s.experience, s.policy) for s in default.setups] == list(PAPER_SETUPS)


def test_shared_simulated_runs_are_planned_once() -> None:
    study = study_from_yaml("tasks: [1, 3]\nseeds: 2")
    units = plan_units(study)
    ids = [u.id for u in units]
    assert len(ids) == len(set(ids))
    kinds = [u.kind for u in units]
    for kind in ("target-rand", "source-rand", "sim-from-sim", "sim-from-real"):
        assert kinds.count(kind) == 4  # one per (task, seed), shared by every setup
    assert kinds.count("target") == 6 * 4
    # paired seeds: every setup of one (task, seed) shares its learner seed
    seeds = {u.learner_seed() for u in units if u.kind == "target" and u.task == 1 and u.seed == 0}
    assert len(seeds) == 1


def test_only_needed_shared_units() -> None:
    study = study_from_yaml("tasks: [1]\nseeds: 1\nsetups: [REAL-RAND/RAND]")
    assert [u.kind for u in plan_units(study)] == ["target-rand", "target"]
    study = study_from_yaml("tasks: [1]\nseeds: 1\nsetups: [MIXED-ALL/SIM-FROM-REAL]")
    assert [u.kind for u in plan_units(study)] == ["target-rand", "sim-from-real", "target"]


def test_precedence_defaults_yaml_flags(tmp_path: Path) -> None:
    path = tmp_path / "s.yaml"
    path.write_text("learning:\n  target_iterations: 7\nexecutor:\n  workers: 3\n")
    assert load_study(path).learning.sim_iterations == 10  # default
    assert load_study(path).learning.target_iterations == 7  # YAML beats default
    flags = dict([parse_override("learning.target_iterations=2"), parse_override("executor.kind=ray")])
    study = load_study(path, overrides=flags)
    assert study.learning.target_iterations == 2  # flag beats YAML
    assert study.executor.kind == "ray" and study.executor.workers == 3


def test_hash_ignores_how_and_where() -> None:
    a = study_from_yaml("tasks: [1]\nexecutor: {workers: 1}\noutput: a")
    b = study_from_yaml("tasks: [1]\nexecutor: {workers: 2, kind: ray}\noutput: b\nname: other")
    c = study_from_yaml("tasks: [1]\nlearning: {target_iterations: 3}")
    assert a.hash() == b.hash()
    assert a.hash() != c.hash()


def _error(text: str, **kw) -> str:
    with pytest.raises(ConfigError) as info:
        study_from_yaml(text, source="bad.yaml", **kw)
    return str(info.value)


def test_broken_yaml_names_the_line() -> None:
    msg = _error("name: x\ntasks: [1, 3\nseeds: 2\n")
    assert "bad.yaml:" in msg and "broken YAML" in msg


def test_unknown_setup_lists_valid_values() -> None:
    msg = _error("name: x\nsetups:\n  - REAL-RAND/RAND\n  - REAL-RANDOM/RAND\n")
    assert "bad.yaml:4" in msg and "setups[1].experience" in msg
    valid = "'REAL-RAND', 'SIM-RAND', 'SIM-ALL', 'MIXED-ALL', 'SIM-CAL-RAND', 'SIM-CAL-ALL' or "
    valid += "'MIXED-CAL-ALL'"
    assert valid in msg
    msg = _error("setups: [7]")
    assert "1..6" in msg


def test_a_calibrated_setups_twin_reads_the_source_simulator_where_it_reads_the_calibrated_one() -> None:
    from transfer.study import Setup

    twins = {
        "SIM-CAL-RAND/RAND": "SIM-RAND/RAND",
        "REAL-RAND/SIM-CAL-FROM-SIM": "REAL-RAND/SIM-FROM-SIM",
        "SIM-CAL-ALL/SIM-CAL-FROM-SIM": "SIM-ALL/SIM-FROM-SIM",
        "MIXED-CAL-ALL/SIM-CAL-FROM-REAL": "MIXED-ALL/SIM-FROM-REAL",
        "REAL-RAND/RAND/GP-SIM-CAL-PRIOR": "REAL-RAND/RAND/GP-SIM-PRIOR",
        "REAL-RAND/SIM-CAL-FROM-REAL/GP-SIM-PRIOR": "REAL-RAND/SIM-FROM-REAL/GP-SIM-PRIOR",
    }
    for name, twin in twins.items():
        setup = Setup.model_validate(name)
        assert setup.twin.name == twin and not setup.twin.calibrated
        # the twin reads the source simulator's units wherever the setup reads the calibrated one's
        assert len(setup.twin.needs) == len(setup.needs)
    assert Setup.model_validate("MIXED-ALL/SIM-FROM-REAL").twin is None


def test_unknown_task_lists_valid_tasks() -> None:
    msg = _error("name: x\ntasks: [1, barrel_roll]\n")
    assert "bad.yaml:2" in msg and "barrel_roll" in msg and "u_turn" in msg


def test_unknown_field_lists_valid_fields() -> None:
    msg = _error("robot:\n  episode_lenght: 3\n")
    assert "bad.yaml:2" in msg and "robot.episode_lenght" in msg and "episode_length" in msg
    msg = _error("learning:\n  optimiser:\n    restart: 2\n")
    assert "bad.yaml:3" in msg and "restarts" in msg


def test_unknown_profile_and_hydro_names() -> None:
    msg = _error("target:\n  profile: ocean\n")
    assert "bad.yaml:2" in msg and "ocean" in msg and "real" in msg
    msg = _error("source:\n  hydro:\n    thrust_gian: 0.3\n")
    assert "thrust_gian" in msg and "thrust_gain" in msg
    msg = _error("source:\n  hydro:\n    thrust_gain: 50\n")
    assert "thrust_gain" in msg and "range" in msg


def test_gp_options_are_checked() -> None:
    msg = _error("learning:\n  gp: {max_exact: 100}\n")
    assert "bad.yaml:2" in msg and "max_exact_points" in msg
    msg = _error("learning:\n  gp:\n    ignored_states: [heading]\n")
    assert "bad.yaml:2" in msg and "heading" in msg and "yaw" in msg and "back_left_encoder" in msg
    study = study_from_yaml("learning:\n  gp: {ignored_states: [yaw]}\n")
    assert study.learning.learner_options()["gp_options"] == {"ignored_states": ["yaw"]}


def test_policy_inputs_screened_starts_and_restart_level_are_checked_and_leave_old_hashes() -> None:
    msg = _error("learning:\n  policy:\n    ignored_states: [heading]\n")
    assert "bad.yaml:3" in msg and "heading" in msg and "roll" in msg
    msg = _error("learning:\n  optimiser: {screen_starts: -2}\n")
    assert "bad.yaml:2" in msg and "screen_starts" in msg
    study = study_from_yaml("learning:\n  policy: {ignored_states: [roll]}\n"
                            "  optimiser: {screen_starts: 8}\n")
    options = study.learning.learner_options()
    assert options["policy_ignored_states"] == ("roll",) and options["screen_starts"] == 8
    phases = study_from_yaml("learning:\n  policy: {ignored_states: [back_left_phase, back_right_phase]}\n")
    blind = ("back_left_phase", "back_right_phase")
    assert phases.learning.learner_options()["policy_ignored_states"] == blind
    assert study_from_yaml("learning:\n  policy: {bias_scale: 1.5}\n").learning.learner_options()[
        "policy_bias_scale"] == 1.5
    assert study_from_yaml("learning:\n  policy: {centres: experience}\n").learning.learner_options()[
        "policy_centres"] == "experience"
    assert "centres" in _error("learning:\n  policy: {centres: anywhere}\n")
    plain = study_from_yaml("name: x\n")
    same = study_from_yaml("name: x\nlearning:\n  policy: {ignored_states: [], bias_scale: 0.0, "
                           "centres: start}\n  optimiser: {screen_starts: 0}\n")
    assert plain.hash() == same.hash() != study_from_yaml("name: x\n" + "learning:\n  optimiser: "
                                                          "{screen_starts: 1}\n").hash()
    skipping = study_from_yaml("name: x\nlearning:\n  optimiser: {restarts: 2, restart_level: 0.5}\n")
    assert skipping.learning.learner_options()["restart_level"] == 0.5
    assert study_from_yaml("name: x\nlearning:\n  optimiser: {restart_level: null}\n").hash() == plain.hash()
    single = study_from_yaml("name: x\nlearning:\n  optimiser: {refined_restarts: false}\n")
    assert single.learning.learner_options()["refined_restarts"] is False and single.hash() != plain.hash()
    same = study_from_yaml("name: x\nlearning:\n  optimiser: {refined_restarts: true}\n")
    assert same.hash() == plain.hash()
    assert "refined_restarts" in _error("learning:\n  optimiser: {refined_restarts: sometimes}\n")
    for bad in ("0", "1.5", ".nan", "soon"):
        msg = _error(f"learning:\n  optimiser:\n    restart_level: {bad}\n")
        assert "bad.yaml:3" in msg and "restart_level" in msg, msg


def test_negative_counts() -> None:
    msg = _error("name: x\nseeds: -1\n")
    assert "bad.yaml:2" in msg and "seeds" in msg
    msg = _error("learning:\n  bootstrap_episodes: -5\n")
    assert "bad.yaml:2" in msg and "greater than 0" in msg
    msg = _error("learning:\n  optimiser: {restarts: -1}\n")
    assert "restarts" in msg


def test_bad_flag_is_blamed_on_the_command_line() -> None:
    msg = _error("tasks: [1]\n", overrides={"learning.target_iterations": -1})
    assert "command line" in msg and "learning.target_iterations" in msg
    with pytest.raises(ConfigError, match="key.path=value"):
        parse_override("learning.target_iterations")


def test_target_import_excludes_profile() -> None:
    msg = _error("target:\n  import: 'mymod:make'\n  profile: real\n")
    assert "either import" in msg
    msg = _error("target:\n  import: mymod\n")
    assert "module:factory" in msg
    study = study_from_yaml("target:\n  import: 'mymod:make'\n  kwargs: {port: 3}\n")
    assert study.target.is_single_robot  # a physical robot queues by default


def test_not_a_mapping(tmp_path: Path) -> None:
    assert "mapping" in _error("- 1\n- 2\n")
    with pytest.raises(ConfigError, match="cannot read"):
        load_study(tmp_path / "missing.yaml")


def test_learner_defaults_match_the_learner() -> None:
    from transfer.pilco import LearnerConfig
    from transfer.study._worker import learner_config

    study = study_from_yaml("{}")
    ours = learner_config(study).model_dump()
    theirs = LearnerConfig().model_dump()
    # two deliberate differences: studies give the GP the flippers' command phases and treat the flipper
    # encoders' GP noise as process noise (the learner serves any robot: pilco's choices)
    assert ours.pop("process_noise") == ("back_left_encoder", "back_right_encoder")
    assert theirs.pop("process_noise") is False
    assert ours["gp_options"].pop("command_phases") == [(1, 2, 1.0), (5, 6, 1.0)]
    assert ours == theirs


def test_command_phases_option() -> None:
    from transfer.study._worker import learner_config

    on = study_from_yaml("robot: {command_period: 0.5}\nlearning: {command_phases: true}\n")
    assert learner_config(on).gp_options["command_phases"] == [(1, 2, 0.5), (5, 6, 0.5)]
    mine = study_from_yaml("learning: {command_phases: true, gp: {command_phases: [[1, 2, 2.0]]}}\n")
    assert learner_config(mine).gp_options["command_phases"] == [[1, 2, 2.0]]  # the explicit one wins
    off = study_from_yaml("learning: {command_phases: false}\n")
    assert "command_phases" not in learner_config(off).gp_options


def test_process_noise_forms() -> None:
    from transfer.study._worker import learner_config

    three = study_from_yaml("robot: {active_flippers: [back_left, back_right, front_left]}\n")
    assert learner_config(three).process_noise == tuple(
        f"{f}_encoder" for f in ("back_left", "back_right", "front_left"))
    for text, want in (("false", False), ("true", True), ("[yaw, depth]", ("yaw", "depth"))):
        assert learner_config(study_from_yaml(f"learning: {{process_noise: {text}}}\n")).process_noise == want
    msg = _error("learning:\n  process_noise: [speed]\n")
    assert "bad.yaml:2" in msg and "speed" in msg and "back_left_encoder" in msg


def test_disturbance_option() -> None:
    from transfer.study._worker import learner_config

    plain = study_from_yaml("{}")
    assert learner_config(plain).disturbance_std == {}
    # an option added after the committed results: left at its default it keeps every study's hash
    assert study_from_yaml("learning: {disturbance_std: {}}\n").hash() == plain.hash()
    set_ = study_from_yaml("learning: {disturbance_std: {yaw_rate: 0.02}}\n")
    assert learner_config(set_).disturbance_std == {"yaw_rate": 0.02}
    assert set_.hash() != plain.hash()
    assert study_from_yaml(set_.to_yaml()) == set_
    msg = _error("learning:\n  disturbance_std: {speed: 0.1}\n")
    assert "bad.yaml:2" in msg and "speed" in msg and "yaw_rate" in msg
    assert ">= 0" in _error("learning:\n  disturbance_std: {yaw_rate: -0.1}\n")


def test_held_out_process_noise_option() -> None:
    from transfer.study._worker import learner_config

    plain = study_from_yaml("{}")
    assert learner_config(plain).held_out_process_noise is False
    assert study_from_yaml("learning: {held_out_process_noise: false}\n").hash() == plain.hash()
    on = study_from_yaml("learning: {held_out_process_noise: true}\n")
    assert learner_config(on).held_out_process_noise is True and on.hash() != plain.hash()
    assert study_from_yaml(on.to_yaml()) == on
    assert "held_out_process_noise" in _error("learning:\n  held_out_process_noise: sometimes\n")


def test_bootstrap_hold_option() -> None:
    from transfer.study._worker import learner_config

    plain = study_from_yaml("{}")
    assert learner_config(plain).bootstrap_hold == 1
    assert study_from_yaml("learning: {bootstrap_hold: 1}\n").hash() == plain.hash()
    held = study_from_yaml("learning: {bootstrap_hold: 4}\n")
    assert learner_config(held).bootstrap_hold == 4 and held.hash() != plain.hash()
    assert study_from_yaml(held.to_yaml()) == held
    msg = _error("learning:\n  bootstrap_hold: 0\n")
    assert "bad.yaml:2" in msg and "bootstrap_hold" in msg and "greater than 0" in msg


def test_bootstrap_commands_option() -> None:
    from transfer.study._worker import learner_config

    plain = study_from_yaml("{}")
    assert learner_config(plain).bootstrap_commands == "uniform"
    assert study_from_yaml("learning: {bootstrap_commands: uniform}\n").hash() == plain.hash()
    binary = study_from_yaml("learning: {bootstrap_commands: binary}\n")
    assert learner_config(binary).bootstrap_commands == "binary" and binary.hash() != plain.hash()
    assert study_from_yaml(binary.to_yaml()) == binary
    grouped = study_from_yaml("learning: {bootstrap_commands: grouped_binary}\n")
    assert learner_config(grouped).bootstrap_commands == "grouped_binary"
    mixed = study_from_yaml("learning: {bootstrap_commands: [uniform, grouped_binary]}\n")
    assert learner_config(mixed).bootstrap_commands == ("uniform", "grouped_binary")
    assert study_from_yaml(mixed.to_yaml()) == mixed
    assert len({plain.hash(), binary.hash(), grouped.hash(), mixed.hash()}) == 4
    assert "at least 1 item" in _error("learning:\n  bootstrap_commands: []\n")
    msg = _error("learning:\n  bootstrap_commands: gaussian\n")
    assert "bad.yaml:2" in msg and "bootstrap_commands" in msg
    assert "'uniform', 'binary' or 'grouped_binary'" in msg


def test_a_task_may_have_its_own_learning_options() -> None:
    """``task_learning`` writes one task's options over ``learning``'s: only that task's learner changes,
    the other tasks' units keep their computation, and a study that does not run the task keeps its hash."""
    from transfer.study._reuse import unit_identity
    from transfer.study._worker import learner_config

    text = "tasks: [1, 4]\nlearning: {bootstrap_hold: 4, optimiser: {restarts: 2}}\n"
    plain = study_from_yaml(text)
    own = study_from_yaml(text + "task_learning:\n  fast_corkscrew: {bootstrap_commands: grouped_binary, "
                          "optimiser: {max_iterations: 7}}\n")
    assert set(own.task_learning) == {4} and own.hash() != plain.hash()
    four, one = learner_config(own, 4), learner_config(own, 1)
    assert (four.bootstrap_commands, four.max_iterations, four.restarts, four.bootstrap_hold) == (
        "grouped_binary", 7, 2, 4)  # merged key by key over learning's
    assert one == learner_config(plain, 1) and one.bootstrap_commands == "uniform"
    assert unit_identity(own, 1) == unit_identity(plain, 1)
    assert unit_identity(own, 4) != unit_identity(plain, 4)
    assert own.with_overrides({"tasks": [1]}).hash() == plain.with_overrides({"tasks": [1]}).hash()
    assert study_from_yaml(text + "task_learning: {4: {bootstrap_hold: 4}}\n").hash() == plain.hash()
    assert study_from_yaml(own.to_yaml()) == own
    # a command-line override reaches one task's options by number
    over = own.with_overrides({"task_learning.1.bootstrap_commands": "binary"})
    assert learner_config(over, 1).bootstrap_commands == "binary" and over.hash() != own.hash()


@pytest.mark.parametrize(
    ("entry", "expected"),
    [
        ("  9: {bootstrap_hold: 2}\n", "unknown task 9; valid tasks: 1 (u_turn)"),
        ("  4: {bootstrap_comands: binary}\n",
         "bad.yaml:3: task_learning.4.bootstrap_comands: unknown field 'bootstrap_comands'; valid fields"),
        ("  4:\n    optimiser: {restarts: -1}\n",
         "bad.yaml:4: task_learning.4.optimiser.restarts: Input should be greater than or equal to 0"),
        ("  4: {target_iterations: 3}\n", "task_learning.4.target_iterations: the episode and iteration "
         "counts (bootstrap_episodes, target_iterations, sim_iterations) are the study's"),
        ("  4: grouped_binary\n", "task_learning.4: learning options, a mapping"),
        ("  4: {}\n  fast_corkscrew: {}\n", "task 4 is given twice"),
    ],
)
def test_bad_task_learning_names_the_task_and_field(entry: str, expected: str) -> None:
    msg = _error("tasks: [1, 4]\ntask_learning:\n" + entry)
    assert expected in msg, msg


def test_exploration_option() -> None:
    from transfer.study._worker import learner_config

    plain = study_from_yaml("{}")
    assert learner_config(plain).exploration == 0.0
    assert study_from_yaml("learning: {exploration: 0.0}\n").hash() == plain.hash()
    on = study_from_yaml("learning: {exploration: -0.5}\n")
    assert learner_config(on).exploration == -0.5 and on.hash() != plain.hash()
    assert "exploration" in _error("learning:\n  exploration: -20\n")


def test_policy_kind_option() -> None:
    from transfer.study._worker import learner_config

    assert learner_config(study_from_yaml("{}")).policy == "rbf"
    study = study_from_yaml("learning: {policy: {kind: rbf_linear}}\n")
    assert learner_config(study).policy == "rbf_linear"
    assert study.hash() != study_from_yaml("{}").hash()
    msg = _error("learning:\n  policy: {kind: rbf_lin}\n")
    assert "bad.yaml:2" in msg and "rbf_linear" in msg


def test_each_task_may_keep_its_own_episode_length() -> None:
    from sim.errors import ConfigError
    from transfer.study._worker import learner_config

    study = study_from_yaml("tasks: [1, 7]\nrobot: {episode_length: task}\n")
    assert study.episode_length(1) == 20 and study.episode_length(7) == 30
    assert learner_config(study, 7).horizon == 30 and learner_config(study, 1).horizon == 20
    with pytest.raises(ConfigError, match="needs the task"):
        learner_config(study)
    fixed = study_from_yaml("tasks: [1, 7]\n")
    assert fixed.episode_length(7) == 20 and fixed.hash() != study.hash()
    assert study_from_yaml(study.to_yaml()) == study
    for bad in ("tasks", 0, -3):
        with pytest.raises(ConfigError, match="episode_length"):
            study_from_yaml(f"robot: {{episode_length: {bad}}}\n")


def test_the_committed_results_keep_their_study_hashes() -> None:
    """A study option added later must leave existing studies' hashes alone, or their results directories
    refuse to resume."""
    import json
    from pathlib import Path

    root = Path(__file__).resolve().parents[1] / "results"
    dirs = [m.parent for m in root.rglob("manifest.json")]  # slices and tuning runs too
    assert len(dirs) > 10
    for d in dirs:
        study = study_from_yaml((d / "study.yaml").read_text(), check_output=False)
        assert study.hash() == json.loads((d / "manifest.json").read_text())["hash"], d


def test_exact_phases_option() -> None:
    import math

    from transfer.study._worker import learner_config

    plain = study_from_yaml("{}")
    assert "linear_outputs" not in learner_config(plain).gp_options
    assert study_from_yaml("learning: {exact_phases: false}\n").hash() == plain.hash()
    on = study_from_yaml("robot: {command_period: 0.5}\nlearning: {exact_phases: true}\n")
    linear = learner_config(on).gp_options["linear_outputs"]
    # the state is 7 body entries, two encoders, then the two phases; each advances by 2 pi T f
    assert [j for j, _ in linear] == [9, 10]
    for (_, a), f in zip(linear, (1, 5), strict=True):
        assert a[11 + f] == 2 * math.pi * 0.5 and sum(abs(c) for c in a) == a[11 + f]
    assert on.hash() != study_from_yaml("robot: {command_period: 0.5}\n").hash()
    assert study_from_yaml(on.to_yaml()) == on
    assert "exact_phases" in _error("learning:\n  exact_phases: sometimes\n")
    assert "learning.exact_phases" in _error("learning:\n  gp: {linear_outputs: [[9, [0.0]]]}\n")


def test_angle_rate_mean_option() -> None:
    from transfer.study._worker import learner_config

    plain = study_from_yaml("{}")
    assert "linear_mean" not in learner_config(plain).gp_options
    assert study_from_yaml("learning: {angle_rate_mean: []}\n").hash() == plain.hash()
    on = study_from_yaml("robot: {command_period: 0.5}\nlearning: {angle_rate_mean: [roll, yaw]}\n")
    mean = learner_config(on).gp_options["linear_mean"]
    # state: roll_rate, pitch_rate, yaw_rate, roll, pitch, yaw, ...: roll follows 0.5 x roll_rate
    assert [j for j, _ in mean] == [3, 5]
    assert [a.index(0.5) for _, a in mean] == [0, 2] and [sum(a) for _, a in mean] == [0.5, 0.5]
    assert on.hash() != plain.hash() and study_from_yaml(on.to_yaml()) == on
    assert "'roll', 'pitch' or 'yaw'" in _error("learning:\n  angle_rate_mean: [depth]\n")
    assert "learning.angle_rate_mean" in _error("learning:\n  gp: {linear_mean: [[3, [0.0]]]}\n")


def test_hold_rate_weight_adds_the_body_rates_to_angle_tasks_losses_only_and_refine_below_defers_it() -> None:
    import math

    import numpy as np
    import torch

    from sim.robots import make_source_robot
    from sim.tasks import get_task
    from transfer.study._worker import make_learner

    plain = study_from_yaml("{}")
    assert plain.learning.hold_rate_weight is None
    assert study_from_yaml("learning: {hold_rate_weight: null}\n").hash() == plain.hash()
    held = study_from_yaml("learning: {hold_rate_weight: 10}\n")
    assert held.learning.hold_rate_weight == 10.0 and held.hash() != plain.hash()
    assert study_from_yaml(held.to_yaml()) == held
    for bad in ("-1", ".nan", ".inf", "fast"):
        msg = _error(f"learning:\n  hold_rate_weight: {bad}\n")
        assert "bad.yaml:2" in msg and "hold_rate_weight" in msg, msg

    u_turn = held.learning.task_with_loss(get_task(1))
    assert {r: u_turn.weights[r] for r in ("roll_rate", "pitch_rate", "yaw_rate")} == dict.fromkeys(
        ("roll_rate", "pitch_rate", "yaw_rate"), 10.0)
    assert all(u_turn.target[r] == 0.0 for r in ("roll_rate", "pitch_rate", "yaw_rate"))
    assert "yaw_rate" not in get_task(1).weights  # the task itself is left alone
    assert held.learning.task_with_loss(get_task(4)) == get_task(4)  # a rate task keeps its loss

    robot = make_source_robot()
    try:
        names = robot.state_space.names
        at_target = np.zeros(robot.state_space.dim)
        at_target[names.index("yaw")] = math.pi
        at_target[names.index("depth")] = get_task(1).target["depth"]
        turning = at_target.copy()
        turning[names.index("yaw_rate")] = 0.1
        states = torch.as_tensor(np.stack([at_target, turning]))
        own = make_learner(robot, get_task(1), plain, seed=0).loss.point(states).numpy()
        shaped = make_learner(robot, get_task(1), held, seed=0).loss.point(states).numpy()
        # on the target at rest both are 0; passing it at 0.1 rad/s costs 1 - exp(-0.5 * 10 * 0.01) only
        # in the shaped loss
        np.testing.assert_allclose(own, [0.0, 0.0], atol=1e-12)
        np.testing.assert_allclose(shaped, [0.0, 1 - math.exp(-0.05)], atol=1e-12)

        # refine_below: the learner's loss is the task's own and the shaped one its refined loss
        refining = study_from_yaml("learning: {hold_rate_weight: 10, refine_below: 0.5}\n")
        assert refining.hash() != held.hash() and study_from_yaml(refining.to_yaml()) == refining
        learner = make_learner(robot, get_task(1), refining, seed=0)
        assert learner.config.refine_below == 0.5
        np.testing.assert_allclose(learner.loss.point(states).numpy(), own, atol=1e-15)
        np.testing.assert_allclose(learner.refined_loss.point(states).numpy(), shaped, atol=1e-15)
        assert make_learner(robot, get_task(1), held, seed=0).refined_loss is None
    finally:
        robot.close()
    msg = _error("learning:\n  refine_below: 0.5\n")
    assert "bad.yaml" in msg and "refine_below" in msg and "hold_rate_weight" in msg, msg


def test_hold_rate_weight_per_rate_weighs_only_the_rates_it_names() -> None:
    """``hold_rate_weight: {yaw_rate: 10, pitch_rate: 4}`` adds those two rates with their own weights and
    leaves the roll rate out; bad names and weights are refused with the field and what is valid."""
    from sim.tasks import get_task

    every = study_from_yaml("learning: {hold_rate_weight: 10}\n")
    some = study_from_yaml("learning: {hold_rate_weight: {yaw_rate: 10, pitch_rate: 4}}\n")
    assert some.learning.hold_rate_weight == {"yaw_rate": 10.0, "pitch_rate": 4.0}
    assert some.hash() != every.hash() and study_from_yaml(some.to_yaml()) == some
    belly = some.learning.task_with_loss(get_task(3))
    assert "roll_rate" not in belly.weights and "roll_rate" not in belly.target
    assert (belly.weights["yaw_rate"], belly.weights["pitch_rate"]) == (10.0, 4.0)
    assert belly.target["yaw_rate"] == belly.target["pitch_rate"] == 0.0
    assert every.learning.task_with_loss(get_task(3)).weights["roll_rate"] == 10.0
    assert some.learning.task_with_loss(get_task(5)) == get_task(5)  # a rate task keeps its loss
    # one rate mapped to every rate's weight is the number's loss
    full = study_from_yaml("learning: {hold_rate_weight: {roll_rate: 10, pitch_rate: 10, yaw_rate: 10}}\n")
    assert full.learning.task_with_loss(get_task(1)) == every.learning.task_with_loss(get_task(1))
    # a task's own refine_below deferral works with the mapping too
    assert study_from_yaml("learning: {hold_rate_weight: {yaw_rate: 10}, refine_below: 0.5}\n").learning \
        .refine_below == 0.5
    for bad, what in (("{yaw: 10}", "roll_rate, pitch_rate, yaw_rate"), ("{}", "names body rates"),
                      ("{yaw_rate: -1}", "hold_rate_weight.yaw_rate"),
                      ("{yaw_rate: fast}", "hold_rate_weight.yaw_rate")):
        msg = _error(f"learning:\n  hold_rate_weight: {bad}\n")
        assert "bad.yaml:2" in msg and what in msg, msg
    for bad in ("0", "-1", ".nan", "soon"):
        msg = _error(f"learning:\n  hold_rate_weight: 10\n  refine_below: {bad}\n")
        assert "bad.yaml:3" in msg and "refine_below" in msg, msg


def test_explore_above_reaches_the_learner_and_needs_an_exploration_weight() -> None:
    plain = study_from_yaml("learning: {exploration: -1.0}\n")
    until = study_from_yaml("learning: {exploration: -1.0, explore_above: 0.6}\n")
    assert until.hash() != plain.hash() and study_from_yaml(until.to_yaml()) == until
    assert "explore_above" not in str(plain.identity())  # unset: earlier studies keep their hashes
    from transfer.study._worker import learner_config

    config = learner_config(until, task=1)
    assert config.explore_above == 0.6 and config.exploration == -1.0
    assert learner_config(plain, task=1).explore_above is None
    msg = _error("learning:\n  explore_above: 0.6\n")
    assert "bad.yaml" in msg and "explore_above" in msg and "exploration" in msg, msg
    for bad in ("0", "-1", ".nan"):
        msg = _error(f"learning:\n  exploration: -1\n  explore_above: {bad}\n")
        assert "bad.yaml:3" in msg and "explore_above" in msg, msg


def test_recalibrate_reaches_the_learner_and_leaves_earlier_hashes() -> None:
    plain = study_from_yaml("name: x\n")
    recal = study_from_yaml("name: x\nlearning: {recalibrate: true}\n")
    assert recal.hash() != plain.hash() and study_from_yaml(recal.to_yaml()) == recal
    assert "recalibrate" not in str(plain.identity())  # unset: earlier studies keep their hashes
    from transfer.study._worker import learner_config

    assert learner_config(recal, task=1).recalibrate and not learner_config(plain, task=1).recalibrate
    msg = _error("learning:\n  recalibrate: sometimes\n")
    assert "bad.yaml:2" in msg and "recalibrate" in msg, msg


def test_loss_width_option_replaces_every_tasks_width() -> None:
    import numpy as np
    import torch

    from sim.robots import make_source_robot
    from sim.tasks import get_task
    from transfer.study._worker import make_learner

    plain = study_from_yaml("{}")
    assert plain.learning.loss_width is None
    assert study_from_yaml("learning: {loss_width: null}\n").hash() == plain.hash()
    mixed = study_from_yaml("learning: {loss_width: [1.0, 0.25]}\n")
    assert mixed.learning.loss_width == (1.0, 0.25) and mixed.hash() != plain.hash()
    assert study_from_yaml(mixed.to_yaml()) == mixed
    narrow = study_from_yaml("learning: {loss_width: 0.5}\n")
    assert narrow.learning.loss_width == 0.5 and narrow.hash() not in (plain.hash(), mixed.hash())
    for bad in ("[]", "0", "-1", "[1.0, .nan]", "wide", "true"):
        msg = _error(f"learning:\n  loss_width: {bad}\n")
        assert "bad.yaml:2" in msg and "loss_width" in msg and "number > 0" in msg, msg

    robot = make_source_robot()
    try:
        task = get_task(1)
        states = np.random.default_rng(0).normal(size=(6, robot.state_space.dim))
        costs = {}
        for study in (plain, mixed, study_from_yaml("learning: {loss_width: 0.25}\n")):
            loss = make_learner(robot, task, study, seed=0).loss
            costs[study.learning.loss_width] = loss.point(torch.as_tensor(states)).numpy()
        assert get_task(1).width == 1.0  # the task itself is left alone
        # the mixture is the mean of one saturating loss per width, and differs from the task's own loss
        np.testing.assert_allclose(costs[(1.0, 0.25)], 0.5 * (costs[None] + costs[0.25]), rtol=1e-12)
        assert not np.allclose(costs[(1.0, 0.25)], costs[None])
    finally:
        robot.close()
