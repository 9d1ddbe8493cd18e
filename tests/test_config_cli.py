"""Config loading and the console scripts."""

import subprocess
import sys

import pytest
import yaml
from pydantic import ValidationError
from typer.testing import CliRunner

from explorer import __version__
from explorer.cli import app as explorer_app
from explorer.config import MissionConfig, dump_config, load_config
from inspector_stub.cli import app as inspector_app


def test_defaults_are_the_briefs_starting_values_or_tuned():
    cfg = MissionConfig()
    assert (cfg.see.tau, cfg.see.a_min_px) == (0.35, 200)
    # DBSCAN eps was tuned on the simulator from the brief's 0.10 to 0.25 (docs/geometry.md).
    assert (cfg.track.dbscan_eps_m, cfg.track.dbscan_min_points, cfg.track.rho, cfg.track.voxel_m) == (
        0.25,
        10,
        0.10,
        0.02,
    )
    assert (cfg.model.ransac_delta_m, cfg.model.ransac_iterations) == (0.03, 1000)
    assert (cfg.plan.area_linkage_m, cfg.inspector.eta_m) == (5.0, 1.0)


def test_yaml_then_overrides(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text(yaml.safe_dump({"track": {"rho": 0.3}, "see": {"prompts": ["iron vein"]}}))
    cfg = load_config(path, ["track.voxel_m=0.05", "plan.n_inspectors=3", "see.prompts=[a, b]"])
    assert cfg.track.rho == 0.3 and cfg.track.voxel_m == 0.05 and cfg.plan.n_inspectors == 3
    assert cfg.see.prompts == ["a", "b"]


def test_dump_and_reload_is_identical(tmp_path):
    cfg = load_config(None, ["model.max_planes=2"])
    dump_config(cfg, tmp_path / "config.yaml")
    assert load_config(tmp_path / "config.yaml") == cfg


@pytest.mark.parametrize("override", ["track.rhoo=0.2", "track.rho=2.0", "nosuch.x=1", "track=3"])
def test_bad_config_is_an_error(override):
    with pytest.raises((ValidationError, ValueError)):
        load_config(None, [override])


def test_override_needs_equals():
    with pytest.raises(ValueError, match="section.field=value"):
        load_config(None, ["track.rho"])


def test_cli_versions_and_config_show():
    runner = CliRunner()
    assert runner.invoke(explorer_app, ["--version"]).output.strip() == f"explorer {__version__}"
    assert runner.invoke(inspector_app, ["--version"]).output.strip().startswith("inspector ")
    shown = runner.invoke(explorer_app, ["config", "show", "--set", "track.rho=0.25"])
    assert shown.exit_code == 0, shown.output
    assert yaml.safe_load(shown.output)["track"]["rho"] == 0.25


def test_version_does_not_import_heavy_modules():
    code = (
        "import sys; from explorer.cli import app; import inspector_stub.cli; "
        "print(sorted(m for m in ('open3d','onnxruntime','zenoh','torch') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out == "[]"


def test_inspector_takes_config_and_per_field_overrides():
    """`inspector listen --set` reaches the Inspector's config and is validated before any
    session opens (a negative stand-off is refused with the field's name)."""
    result = CliRunner().invoke(
        inspector_app,
        ["listen", "--connect", "tcp/127.0.0.1:1", "--mission", "m", "--out", "unused", "--set", "inspector.eta_m=-1"],
    )
    assert result.exit_code == 2 and "eta_m" in result.output, result.output
    result = CliRunner().invoke(
        inspector_app,
        [
            "listen",
            "--connect",
            "tcp/127.0.0.1:1",
            "--mission",
            "m",
            "--out",
            "unused",
            "--set",
            "inspector.footprint=1",
        ],
    )
    assert result.exit_code == 2 and "footprint" in result.output, result.output
    result = CliRunner().invoke(
        inspector_app, ["listen", "--connect", "tcp/127.0.0.1:1", "--mission", "m", "--out", "unused", "--eta", "0"]
    )
    assert result.exit_code == 2 and "eta_m" in result.output, result.output


def test_every_output_gets_its_config_and_it_reloads(tmp_path):
    from explorer.config import InspectorConfig
    from explorer.nodes.common import write_node_config
    from inspector_stub.node import write_inspector_config

    cfg = load_config(None, [f"nodes.state_dir={tmp_path / 'state'}", "track.rho=0.3"])
    for node in ("handover", "map", "perceive"):
        assert load_config(write_node_config(cfg, node)) == cfg
    assert (tmp_path / "state" / "config" / "map.yaml").is_file()
    inspector = InspectorConfig(eta_m=1.5, footprint_m=0.25)
    path = write_inspector_config(tmp_path / "inspector", inspector)
    assert path == tmp_path / "inspector" / "config.yaml"
    assert load_config(path).inspector == inspector
