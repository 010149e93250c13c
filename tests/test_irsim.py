"""The IR-SIM adapter: end-to-end runs, estimates against IR-SIM's states, IR-SIM as judge."""

from __future__ import annotations

import dataclasses
import json
import math
import textwrap
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("irsim")

from btd_qp.cli import main
from btd_qp.exceptions import ConfigurationError
from btd_qp.irsim import (
    IRSIM_PLANNERS,
    StaticShapes,
    bundled_worlds,
    load_world,
    run_world,
)
from btd_qp.irsim.adapter import IRSimMetrics
from btd_qp.sim.sensing import SensorConfig


def _world(tmp_path: Path, text: str, name: str = "tiny") -> Path:
    path = tmp_path / f"{name}.yaml"
    path.write_text(textwrap.dedent(text))
    return path


def _tiny(tmp_path: Path, kinematics: str) -> Path:
    # a 1.0 m/s robot: the adapter's cruise speed is 0.8 m/s, at which the preset's field
    # displacement stalled the planner at the start of this small world (docs/irsim.md §7)
    vel = "[1.0, 1.0]" if kinematics == "omni" else "[1.0, 2.0]"
    vmin = "[-1.0, -1.0]" if kinematics == "omni" else "[-1.0, -2.0]"
    return _world(
        tmp_path,
        f"""
        world: {{height: 4, width: 7, step_time: 0.1, collision_mode: unobstructed_obstacles}}
        robot:
          - kinematics: {{name: {kinematics}}}
            shape: {{name: circle, radius: 0.25}}
            state: [1.0, 2.0, 0]
            goal: [5.5, 2.0, 0]
            goal_threshold: 0.3
            vel_max: {vel}
            vel_min: {vmin}
        obstacle:
          - kinematics: {{name: omni}}
            shape: {{name: circle, radius: 0.3}}
            state: [4.0, 3.6, 0]
            goal: [4.0, 0.4, 0]
            behavior: {{name: dash}}
            vel_max: [0.4, 0.4]
          - shape: {{name: circle, radius: 0.3}}
            state: [3.0, 0.8, 0]
          - shape: {{name: rectangle, length: 0.6, width: 0.6}}
            state: [2.5, 3.4, 0]
          - shape: {{name: linestring, vertices: [[0, 0], [7, 0]]}}
            state: [0, 0, 0]
        custom: {{time_limit: 20}}
        """,
        name=f"tiny_{kinematics}",
    )


# --------------------------------------------------------------------------- end to end


@pytest.mark.parametrize("kinematics", ["omni", "diff"])
def test_tiny_world_end_to_end(tmp_path: Path, kinematics: str) -> None:
    path = _tiny(tmp_path, kinematics)
    for seed in range(4):
        run = run_world(path, "btd-pfp", seed=seed)
        m = run.metrics
        # every seed arrives, without collision (with the preset's displacement: none did)
        assert m.success and not m.collided, (seed, m.end_reason, m.collision_time)
        assert m.end_reason == "arrived"
        assert run.cycle_times.shape == (m.n_cycles,)
        assert m.min_clearance > 0
        # the executed path is at least the straight distance it covered
        assert m.path_length >= np.hypot(*(run.robot_path[-1] - run.robot_path[0])) - 1e-12
        # IR-SIM's arrival test: the last position, not the one before, is within the goal
        # threshold of the goal, and the time is the number of steps times dt
        assert np.hypot(*(run.robot_path[-1] - [5.5, 2.0])) < 0.3
        assert np.hypot(*(run.robot_path[-2] - [5.5, 2.0])) >= 0.3
        assert m.time == pytest.approx(m.n_cycles * 0.1)


@pytest.mark.parametrize("planner", ["pfp", "khatib", "rvo", "sfm"])
def test_every_planner_runs_in_the_tiny_world(tmp_path: Path, planner: str) -> None:
    run = run_world(_tiny(tmp_path, "omni"), planner, seed=0, time_limit=8.0)
    m = run.metrics
    assert m.planner == planner and m.end_reason in ("arrived", "collision", "time limit")
    assert m.success == (m.end_reason == "arrived")
    assert run.robot_path.shape == (m.n_cycles + 1, 2)


def test_equal_seeds_give_equal_runs(tmp_path: Path) -> None:
    path = _tiny(tmp_path, "diff")
    a = run_world(path, "btd-pfp", seed=5, jitter=0.3, time_limit=3.0)
    b = run_world(path, "btd-pfp", seed=5, jitter=0.3, time_limit=3.0)
    c = run_world(path, "btd-pfp", seed=6, jitter=0.3, time_limit=3.0)
    assert a.metrics.deterministic_dict() == b.metrics.deterministic_dict()
    np.testing.assert_array_equal(a.robot_path, b.robot_path)
    assert not np.array_equal(a.obstacle_paths[0], c.obstacle_paths[0])  # other jitter


def test_jitter_moves_only_movable_objects_and_by_at_most_r(tmp_path: Path) -> None:
    path = _tiny(tmp_path, "omni")
    base = run_world(path, "rvo", seed=1, time_limit=0.1)
    for seed in range(4):
        moved = run_world(path, "rvo", seed=seed, jitter=0.5, time_limit=0.1)
        shift = np.hypot(*(moved.obstacle_paths[0] - base.obstacle_paths[0]).T)
        assert shift[0] <= 0.5 + 1e-12  # the dash obstacle
        assert shift[1] == 0.0  # the static circle stays
        np.testing.assert_array_equal(moved.robot_path[0], base.robot_path[0])


# --------------------------------------------------------------------------- estimation


def _watching_world(tmp_path: Path, obstacles: str, name: str = "tiny") -> Path:
    """A 10 m room whose robot stays put (0.01 m/s, goal 0.5 m away) to watch ``obstacles``
    (the YAML list under ``obstacle:``, indented by 10 spaces in the test's text)."""
    room = """
        world: {height: 10, width: 10, step_time: 0.1, collision_mode: unobstructed}
        robot:
          - kinematics: {name: omni}
            shape: {name: circle, radius: 0.2}
            state: [1.0, 1.0, 0]
            goal: [1.0, 1.5, 0]
            vel_max: [0.01, 0.01]
        obstacle:
"""
    return _world(tmp_path, room + obstacles.lstrip("\n"), name)


def test_obstacle_estimates_match_irsim_states_within_the_sensor_noise(tmp_path: Path) -> None:
    path = _watching_world(
        tmp_path,
        """
          - number: 3
            kinematics: {name: omni}
            shape: {name: circle, radius: 0.3}
            behavior: {name: dash}
            distribution: {name: manual}
            state: [[3, 3, 0], [8, 4, 0], [5, 9, 0]]
            goal: [[30, 3, 0], [8, 40, 0], [-20, -16, 0]]
            vel_max: [[0.6, 0.6], [0.5, 0.5], [0.7, 0.7]]
        """,
    )
    sensors = SensorConfig()
    run = run_world(path, "btd-pfp", seed=11, time_limit=6.0, record=True)
    assert run.metrics.end_reason == "time limit"
    est = run.obstacle_estimates[:, :, :2]
    truth = run.obstacle_paths
    err = est - truth
    P = run.obstacle_covariances[:, :, :2, :2]
    # normalised estimation error squared: chi-square with 2 degrees of freedom when the
    # filter is consistent (mean 2); averaged over 3 obstacles x 61 instants
    nees = np.einsum(
        "ki,kij,kj->k", err.reshape(-1, 2), np.linalg.inv(P.reshape(-1, 2, 2)), err.reshape(-1, 2)
    )
    assert 0.5 < nees.mean() < 4.0
    # the filter sees noisy measurements, not the truth, and does better than one of them
    rms = float(np.sqrt((err**2).sum(axis=-1).mean()))
    assert 0.005 < rms < sensors.obstacle_noise * math.sqrt(2)
    # the velocity estimate follows IR-SIM's own velocities (dash at vel_max along the goal)
    v_true = np.diff(truth, axis=0)[-10:].mean(axis=0) / 0.1
    v_est = run.obstacle_estimates[-1, :, 2:]
    assert np.abs(v_est - v_true).max() < 0.25


def test_velocity_priors_are_the_traffics_first_step_velocities(tmp_path: Path) -> None:
    # IR-SIM starts every object at rest and a dash walker holds its full speed from the
    # first step on; the filters' priors are that velocity plus the sensing model's noise
    # (initial_velocity_std), so the prior's error normalised by that standard deviation
    # is a standard normal draw: over 4 walkers x 2 axes x 6 seeds its mean square is ~1
    # (chi-square, 48 degrees of freedom: above 1.6 with probability below 0.5 %). Priors
    # around the state's zero velocity instead give (0.8 / 0.2)^2 = 16 on the moving axis.
    path = _watching_world(
        tmp_path,
        """
          - number: 4
            kinematics: {name: omni}
            shape: {name: circle, radius: 0.3}
            behavior: {name: dash}
            distribution: {name: manual}
            state: [[3, 2, 0], [8, 2, 0], [3, 8, 0], [8, 8, 0]]
            goal: [[3, 40, 0], [-30, 2, 0], [40, 8, 0], [8, -30, 0]]
            vel_max: [[0.8, 0.8], [0.8, 0.8], [0.8, 0.8], [0.8, 0.8]]
            vel_min: [[-0.8, -0.8], [-0.8, -0.8], [-0.8, -0.8], [-0.8, -0.8]]
          - shape: {name: circle, radius: 0.3}
            state: [5, 5, 0]
        """,
        name="walkers",
    )
    std = SensorConfig().initial_velocity_std
    z = []
    for seed in range(6):
        run = run_world(path, "btd-pfp", seed=seed, jitter=0.3, time_limit=0.2)
        # IR-SIM's velocity over the first step, from the true centres it moved between
        first_step = (run.obstacle_paths[1] - run.obstacle_paths[0]) / 0.1
        assert np.abs(np.hypot(*first_step[:4].T) - 0.8).max() < 1e-9
        assert np.abs(first_step[4]).max() == 0.0  # the static circle
        z.append((run.obstacle_estimates[0, :4, 2:] - first_step[:4]) / std)
    assert float(np.mean(np.square(z))) < 1.6


# --------------------------------------------------------------------------- IR-SIM judges


def test_a_staged_collision_is_reported_by_irsim(tmp_path: Path) -> None:
    path = _world(
        tmp_path,
        """
        world: {height: 6, width: 10, step_time: 0.1, collision_mode: stop}
        robot:
          - kinematics: {name: omni}
            shape: {name: circle, radius: 0.3}
            state: [2.0, 3.0, 0]
            goal: [2.0, 5.0, 0]
            vel_max: [0.01, 0.01]
            vel_min: [-0.01, -0.01]
        obstacle:
          - kinematics: {name: omni}
            shape: {name: circle, radius: 0.5}
            state: [8.0, 3.0, 0]
            goal: [0.0, 3.0, 0]
            behavior: {name: dash}
            vel_max: [1.5, 1.5]
            vel_min: [-1.5, -1.5]
            name: rammer
        """,
    )
    m = run_world(path, "btd-pfp", seed=0).metrics
    assert m.collided and not m.success and m.end_reason == "collision"
    assert m.collision_with == "rammer"
    # contact when the 6 m gap minus both radii (5.2 m) is closed at 1.5 m/s, give or take
    # the robot's crawl (0.01 m/s), at the first step of IR-SIM's discrete check after it
    assert 5.2 / 1.51 - 1e-9 <= m.collision_time <= 5.2 / 1.49 + 0.1 + 1e-9
    assert m.min_clearance == 0.0


# --------------------------------------------------------------------------- shapes


def test_static_shapes_discs_are_at_the_shapes_distance() -> None:
    import shapely

    box = shapely.Polygon([(0, 0), (2, 0), (2, 1), (0, 1)])
    ell = shapely.Polygon([(4, 0), (7, 0), (7, 1), (5, 1), (5, 3), (4, 3)])  # non-convex
    wall = shapely.LineString([(0, 5), (8, 5), (8, 9)])
    shapes = StaticShapes([("box", box), ("ell", ell), ("wall", wall)])
    rng = np.random.default_rng(0)
    for p in rng.uniform([-2, -2], [10, 4.5], size=(300, 2)):
        point = shapely.Point(p)
        if any(g.contains(point) for g in (box, ell)):
            continue
        exact = min(g.distance(point) for g in (box, ell, wall))
        discs = shapes.estimates(p)
        gaps = [np.hypot(*(d.x[:2] - p)) - d.radius for d in discs]
        # the nearest disc is exactly as far as the nearest shape, and none is nearer
        assert min(gaps) == pytest.approx(exact, abs=1e-9)
        assert shapes.distance(p) == pytest.approx(exact, abs=1e-9)
        for d in discs:
            assert np.all(d.P == 0) and np.all(d.x[2:] == 0)


def test_a_corner_of_a_wall_counts_once() -> None:
    import shapely

    wall = shapely.LineString([(0, 0), (4, 0), (4, 4)])  # the robot faces the outer corner
    discs = StaticShapes([("wall", wall)]).estimates([6.0, -2.0])
    assert len(discs) == 1


# --------------------------------------------------------------------------- CLI


def test_cli_json_has_runs_and_a_summary(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    path = _tiny(tmp_path, "omni")
    code = main(
        [
            "irsim",
            str(path),
            "--planner",
            "btd-pfp,rvo",
            "--runs",
            "2",
            "--seed",
            "4",
            "--json",
            "--no-animation",
            "--no-progress",
            "--executor",
            "serial",
            "--out",
            str(tmp_path / "out"),
        ]
    )
    captured = capsys.readouterr()
    assert code == 0
    payload = json.loads(captured.out)  # stdout is the JSON object and nothing else
    assert payload["command"] == "irsim"
    assert len(payload["runs"]) == 4
    for record in payload["runs"]:
        assert {"planner", "seed", "success", "collided", "time", "metrics"} <= set(record)
        assert {
            "min_clearance",
            "path_length",
            "max_curvature",
            "rms_jerk",
            "cycle_time_median",
            "cycle_time_p99",
            "step_time",
        } <= set(record["metrics"])
    seeds = {r["planner"]: [] for r in payload["runs"]}
    for r in payload["runs"]:
        seeds[r["planner"]].append(r["seed"])
    assert seeds["btd-pfp"] == seeds["rvo"]  # paired: the same seeds for every planner
    summary = {s["planner"]: s for s in payload["summary"]}
    assert set(summary) == {"btd-pfp", "rvo"}
    s = summary["btd-pfp"]
    k, n = s["success"], s["runs"]
    assert n == 2 and s["success_rate"] == k / n
    if k == n:  # Wilson lower bound at p = 1 is n / (n + z²)
        assert s["success_ci"][0] == pytest.approx(n / (n + 1.959964**2), rel=1e-6)
    assert (tmp_path / "out" / "irsim_tiny_omni_runs.csv").is_file()


def test_cli_writes_a_gif_unless_told_not_to(tmp_path: Path) -> None:
    path = _tiny(tmp_path, "omni")
    out = tmp_path / "out"
    args = [
        "irsim",
        str(path),
        "--planner",
        "sfm",
        "--runs",
        "1",
        "--no-progress",
        "--executor",
        "serial",
        "--time-limit",
        "1",
        "--out",
        str(out),
    ]
    assert main(args) == 0
    gif = out / "irsim_tiny_omni_sfm.gif"
    assert gif.read_bytes()[:6] in (b"GIF87a", b"GIF89a")


BAD_WORLDS = {
    "not_yaml": ("world: {width: 5\nrobot: [", "not valid YAML"),
    "no_robot": ("world: {width: 5}\nobstacle:\n  - shape: {name: circle}\n", "robot"),
    "list_top": ("- 1\n- 2\n", "top level must be a mapping"),
    "moving_polygon": (
        """
        robot:
          - kinematics: {name: omni}
            goal: [4, 4, 0]
        obstacle:
          - kinematics: {name: omni}
            shape: {name: rectangle, length: 1, width: 1}
            behavior: {name: dash}
            goal: [1, 1, 0]
        """,
        "obstacle[0]: a moving rectangle cannot be handled",
    ),
    "compound": (
        """
        robot:
          - kinematics: {name: diff}
            goal: [4, 4, 0]
        obstacle:
          - shape: {name: compound, parts: [{name: circle, radius: 0.2}]}
        """,
        "obstacle[0]: shape 'compound' is not supported",
    ),
    "acker": (
        """
        robot:
          kinematics: {name: acker}
          shape: {name: rectangle, length: 1, width: 0.5}
          goal: [4, 4, 0]
        """,
        "robot: robot 0 has kinematics 'acker'",
    ),
    "planner_unknown": (
        """
        robot:
          - kinematics: {name: omni}
            goal: [4, 4, 0]
        custom: {planner: {repulsion: 3.0}}
        """,
        "custom.planner.repulsion: not a planner setting",
    ),
    "planner_value": (
        """
        robot:
          - kinematics: {name: omni}
            goal: [4, 4, 0]
        custom: {planner: {repulsive_gain: -1}}
        """,
        "custom.planner: repulsive_gain must be finite",
    ),
    "grid_map": (
        """
        world: {obstacle_map: some.png}
        robot:
          - kinematics: {name: omni}
            goal: [4, 4, 0]
        """,
        "world.obstacle_map",
    ),
}


@pytest.mark.parametrize("case", sorted(BAD_WORLDS))
def test_bad_worlds_give_one_clear_error(
    tmp_path: Path, capsys: pytest.CaptureFixture, case: str
) -> None:
    text, expected = BAD_WORLDS[case]
    path = _world(tmp_path, text, name=case)
    with pytest.raises(ConfigurationError, match=expected.replace("[", r"\[").replace("]", r"\]")):
        load_world(path)
    code = main(["irsim", str(path), "--runs", "1", "--no-progress", "--executor", "serial"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2
    assert len(err) == 1 and err[0].startswith("btd-qp irsim: error: ")
    assert str(path) in err[0] and expected in err[0]


def test_bad_options_give_one_line(capsys: pytest.CaptureFixture) -> None:
    for args in (["--runs", "0"], ["--jitter", "-1"], ["--seed", "x"]):
        with pytest.raises(SystemExit) as stop:  # argparse: rejected before anything runs
            main(["irsim", "crossing", *args, "--no-progress"])
        assert stop.value.code == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "error" in err[0] and args[0] in err[0], (args, err)
    assert main(["irsim", "crossing", "--planner", "astar", "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "astar" in err[0]


def test_a_missing_world_file_is_named(capsys: pytest.CaptureFixture, tmp_path: Path) -> None:
    missing = tmp_path / "nowhere.yaml"
    assert main(["irsim", str(missing), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(missing) in err[0] and "no such world file" in err[0]


def test_bundled_worlds_load_by_name() -> None:
    worlds = bundled_worlds()
    assert {"crossing", "crowd", "corridor"} <= set(worlds)
    kinds = {load_world(name).robot_kinematics for name in worlds}
    assert kinds == {"omni", "diff"}
    assert load_world("crossing.yaml").path == worlds["crossing"].resolve()


def test_a_worlds_planner_settings_are_the_planners(tmp_path: Path) -> None:
    from btd_qp.irsim import planner_config

    plain = _tiny(tmp_path, "omni")
    tuned = _world(
        tmp_path,
        plain.read_text().replace(
            "custom: {time_limit: 20}", "custom: {time_limit: 20, planner: {repulsive_gain: 3.0}}"
        ),
        name="tuned",
    )
    assert load_world(tuned).planner_settings == {"repulsive_gain": 3.0}
    assert load_world(plain).planner_settings == {}
    robot = load_world(plain).make_env().robot_list[0]
    cfg = planner_config(robot, repulsive_gain=3.0)
    assert cfg.repulsive_gain == 3.0 and cfg.max_speed == planner_config(robot).max_speed
    # the file's settings give exactly the run of the same config passed explicitly
    a = run_world(tuned, "btd-pfp", seed=2, time_limit=3.0)
    b = run_world(plain, "btd-pfp", seed=2, time_limit=3.0, pfp=cfg)
    c = run_world(plain, "btd-pfp", seed=2, time_limit=3.0)
    np.testing.assert_array_equal(a.robot_path, b.robot_path)
    assert not np.array_equal(a.robot_path, c.robot_path)


@pytest.mark.slow
def test_a_walker_met_by_the_wall_is_passed_more_often_with_the_corridors_setting(
    tmp_path: Path,
) -> None:
    # the corridor's failure mode (docs/irsim.md §7), staged small: the robot starts 1.1 m
    # from the upper wall of a 4 m corridor, a walker comes head on 0.2 m below its line, so
    # the side it is on is the narrow one (0.95 m between walker and wall for a 0.6 m robot).
    # Measured, seeds 0-11, with the filters' priors at the walker's real velocity: the
    # preset's repulsive_gain 0.5 arrived in 5 of 12, the corridor file's 3.0 in 9 of 12
    # (every failure a collision). (With priors at the state's zero velocity, which made
    # the walker look parked for the first second: 8 and 12 of 12.)
    path = _world(
        tmp_path,
        """
        world: {height: 4, width: 10, step_time: 0.1, collision_mode: unobstructed_obstacles}
        robot:
          - kinematics: {name: omni}
            shape: {name: circle, radius: 0.3}
            state: [1.0, 2.9, 0]
            goal: [9.0, 2.0, 0]
            goal_threshold: 0.3
            vel_max: [1.2, 1.2]
            vel_min: [-1.2, -1.2]
        obstacle:
          - kinematics: {name: omni}
            shape: {name: circle, radius: 0.35}
            behavior: {name: dash}
            state: [4.0, 2.7, 0]
            goal: [-1.0, 2.7, 0]
            vel_max: [0.7, 0.7]
            vel_min: [-0.7, -0.7]
          - shape: {name: linestring, vertices: [[10, 0], [0, 0], [0, 4], [10, 4]]}
            state: [0, 0, 0]
        custom:
          time_limit: 20
          planner:
            repulsive_gain: 3.0
            field_iterations: 3
            displacement_time: 1.0
            turn_weight: 0.0
        """,
        name="walker_by_the_wall",
    )
    world = load_world(path)
    assert world.planner_settings == load_world("corridor").planner_settings
    preset = dataclasses.replace(
        world, planner_settings={**world.planner_settings, "repulsive_gain": 0.5}
    )
    corridor = [run_world(world, "btd-pfp", seed=seed).metrics for seed in range(12)]
    weak = [run_world(preset, "btd-pfp", seed=seed).metrics for seed in range(12)]
    for m in corridor + weak:
        assert m.success != m.collided  # nothing else ends these runs
    arrived = sum(m.success for m in corridor)
    assert arrived >= 8 and arrived - sum(m.success for m in weak) >= 3
    assert min(m.min_clearance for m in corridor if m.success) > 0.3


def test_metrics_record_layout() -> None:
    names = IRSimMetrics.field_names()
    assert set(IRSimMetrics.RECORD_FIELDS) <= set(names)
    assert set(IRSIM_PLANNERS) == {"btd-pfp", "pfp", "khatib", "rvo", "sfm"}


@pytest.mark.slow
def test_a_batch_gives_the_same_records_on_a_process_pool(tmp_path: Path) -> None:
    from btd_qp.irsim.batch import IRSimBatchConfig, run_batch
    from btd_qp.sim.executors import ProcessExecutor, SerialExecutor

    config = IRSimBatchConfig(
        world=str(_tiny(tmp_path, "diff")),
        planners=("btd-pfp", "rvo"),
        runs=2,
        jitter=0.3,
        time_limit=4.0,
    )
    serial = run_batch(config, SerialExecutor())
    with ProcessExecutor(2) as pool:
        parallel = run_batch(config, pool)
    assert [r.deterministic_dict() for r in serial.records] == [
        r.deterministic_dict() for r in parallel.records
    ]
    assert [(r.planner, r.run_index) for r in serial.records] == [
        ("btd-pfp", 0),
        ("rvo", 0),
        ("btd-pfp", 1),
        ("rvo", 1),
    ]
