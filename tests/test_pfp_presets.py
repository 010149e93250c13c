"""The planner presets (``--settings paper|simulation``) and the planners' walls."""

from __future__ import annotations

import json

import numpy as np
import pytest

from btd_qp.cli import main
from btd_qp.exceptions import ConfigurationError
from btd_qp.pfp import BTDPFPPlanner, PFPPlanner
from btd_qp.sim.loop import (
    PFP_PRESETS,
    PRESET_NAMES,
    SimulationConfig,
    make_planner,
    simulate,
    simulation_pfp_config,
)
from btd_qp.sim.world import default_scenario


def test_paper_preset_keeps_the_papers_layout():
    paper = simulation_pfp_config(0.4, "paper")
    assert (paper.period, paper.horizon, paper.num_points) == (2.0, 14.0, 8)
    planner = BTDPFPPlanner(paper)
    # the Fig. 3 breakpoints: joints midway between the predicted instants
    np.testing.assert_allclose(planner._breakpoints_rel, [0, 1, 3, 5, 7, 9, 11, 13, 14])
    assert planner.operator.layout.degree >= 3  # freedom for the smoothness cost (fact 1)
    sim = simulation_pfp_config(0.4)
    assert sim == simulation_pfp_config(0.4, "simulation")
    assert set(PRESET_NAMES) == set(PFP_PRESETS)
    with pytest.raises(ConfigurationError, match="unknown settings"):
        simulation_pfp_config(0.4, "fast")


def test_simulation_gives_the_planners_the_room():
    planner = make_planner("btd-pfp", simulation_pfp_config(0.4, "paper"))
    assert planner.room is None
    simulate(default_scenario(), planner, config=SimulationConfig(time_limit=0.3), record=False)
    assert planner.room == (0.0, 0.0, 20.0, 20.0)
    assert PFPPlanner().room is None


@pytest.mark.parametrize("settings", ["paper", "simulation"])
def test_montecarlo_settings_flag_keeps_the_json_keys(tmp_path, capsys, settings):
    args = ["montecarlo", "--runs", "1", "--time-limit", "1", "--executor", "serial"]
    args += ["--planner", "btd-pfp", "--json", "--no-progress", "--out", str(tmp_path)]
    assert main([*args, "--settings", settings]) == 0
    payload = json.loads(capsys.readouterr().out)
    assert payload["settings"] == settings
    for key in ("command", "summary", "files"):
        assert key in payload
    assert main(args) == 0  # default: simulation
    default = json.loads(capsys.readouterr().out)
    assert default["settings"] == "simulation" and set(default) == set(payload)


@pytest.mark.slow  # renders a snapshot sheet (~20 s on the loaded 2-core machine)
def test_simulate_settings_flag(tmp_path, capsys):
    args = ["simulate", "--no-animation", "--json", "--time-limit", "1", "--out", str(tmp_path)]
    assert main([*args, "--settings", "paper"]) == 0
    payload = json.loads(capsys.readouterr().out)
    assert payload["settings"] == "paper" and payload["runs"][0]["planner"] == "btd-pfp"
    with pytest.raises(SystemExit) as exc:  # argparse: one usage line, exit status 2
        main([*args, "--settings", "fast"])
    assert exc.value.code == 2
    assert "invalid choice" in capsys.readouterr().err
