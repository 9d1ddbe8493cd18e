"""The simulator's fleet configuration (explorer/sim/fleet.py) without rendering: what a fleet
config refuses, where the anchors lie on the network loop, and the stretches two robots drive;
the recordings themselves are checked in tests/test_fleet.py."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from pydantic import ValidationError

from explorer.sim.fleet import FleetRobot, FleetSimConfig, anchors, fleet_mine, stretch_route, two_robot_fleet
from explorer.sim.run import build_world

ROOT = Path(__file__).parents[1]


def test_a_fleet_config_refuses_what_it_cannot_drive():
    robot = dict(name="alpha", from_m=1.5, to_m=30.0, seed=1)
    with pytest.raises(ValidationError, match="network"):
        FleetSimConfig(sim=fleet_mine(layout="straight"), robots=[robot])
    with pytest.raises(ValidationError, match="names must differ"):
        FleetSimConfig(sim=fleet_mine(), robots=[robot, robot])
    with pytest.raises(ValidationError, match="shorter than 2 m"):
        FleetRobot(name="alpha", from_m=3.0, to_m=4.0, seed=1)
    with pytest.raises(ValidationError):
        FleetRobot(name="Alpha One", from_m=0.0, to_m=10.0, seed=1)  # not a key-safe name


def test_two_robots_meet_at_the_first_junction_or_stay_apart():
    sim = fleet_mine(seed=1)
    world = build_world(sim)
    at = anchors(world, sim)
    junction = world.drifts[2][0]  # the first cross-cut's end on drift A
    back = world.route.at(np.array([at["junction_return"]]))[0, :2]
    assert np.linalg.norm(back - junction) < 1.0 and at["junction_return"] > 100.0
    together = two_robot_fleet(sim, overlap_m=20.0)
    apart = two_robot_fleet(sim, overlapping=False)
    alpha, bravo = together.robots
    assert alpha.start_pose_told and not bravo.start_pose_told and alpha.seed != bravo.seed
    paths = {}
    for name, robot in (("alpha", alpha), ("bravo", bravo), ("apart", apart.robots[1])):
        s0, s1 = at[robot.anchor] + robot.from_m, at[robot.anchor] + robot.to_m
        route = stretch_route(world.route, s0, s1)
        assert route.length == pytest.approx(s1 - s0, abs=0.1)
        paths[name] = route.xyz[:, :2]
    from scipy.spatial import cKDTree

    alpha_tree = cKDTree(paths["alpha"])
    shared = (alpha_tree.query(paths["bravo"])[0] < 1.0).sum() * 0.05  # metres of bravo's path on alpha's
    assert shared >= 20.0
    assert alpha_tree.query(paths["apart"])[0].min() > sim.network_spacing_m - 2.0  # never on drift A


def test_sim_fleet_says_what_is_wrong_with_its_config(tmp_path):
    bad = tmp_path / "fleet.yaml"
    bad.write_text("sim: {layout: straight}\nrobots: [{name: alpha, from_m: 1.5, to_m: 30.0, seed: 1}]\n")
    done = subprocess.run(
        [sys.executable, "-m", "explorer", "sim-fleet", "--out", str(tmp_path / "out"), "--fleet-config", str(bad)],
        cwd=ROOT,
        capture_output=True,
        text=True,
    )
    assert done.returncode == 2 and "network" in done.stderr and "Traceback" not in done.stderr
