"""Every input format from the command line (issue 24 parts 1, 4, 5): `explorer run --input` and
`explorer bag-info` on rosbag2 (MCAP, sqlite3) and ROS 1 bags written here with `rosbags`, KITTI
odometry sequences and raw drives written here, and the real KITTI object frames and PJLab
layout in ../shared/data; a run that maps nothing, and damaged or truncated input of every
format, end with one line and exit 2 (the CLI run as a subprocess, as a user runs it)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from bag_writers import damage, truncate, write_bag, write_kitti_odometry, write_kitti_raw, write_truth

from explorer.datasets.detect import UnknownInput, detect_input
from explorer.pcd import read_pcd

ROOT = Path(__file__).resolve().parents[1]
N = 8  # frames of the small recordings


def explorer(*args: str, timeout: float = 240.0) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    return subprocess.run(
        [sys.executable, "-m", "explorer", *args], capture_output=True, text=True, timeout=timeout, cwd=ROOT, env=env
    )


def error_lines(result: subprocess.CompletedProcess) -> list[str]:
    """stderr's `explorer: error:` lines; a traceback anywhere fails the test."""
    assert "Traceback" not in result.stderr and "Traceback" not in result.stdout, result.stderr[-3000:]
    return [line for line in result.stderr.splitlines() if line.startswith("explorer: error: ")]


def one_error(result: subprocess.CompletedProcess) -> str:
    """The run failed with exit 2 and ended with exactly one error line; returns it."""
    assert result.returncode == 2, (result.returncode, result.stdout[-2000:], result.stderr[-3000:])
    lines = error_lines(result)
    assert len(lines) == 1, result.stderr[-3000:]
    assert result.stderr.strip().splitlines()[-1] == lines[0]
    return lines[0]


def wall_spread(map_pcd: Path, above: float) -> tuple[float, float, int]:
    """(mean x, std x, count) of the map's points above z = `above`: the wall the recordings face.
    A wrong pose smears it along x; right poses keep it one voxel thick."""
    cloud = read_pcd(map_pcd)
    wall = cloud["z"] > above
    return float(cloud["x"][wall].mean()), float(cloud["x"][wall].std()), int(wall.sum())


@pytest.fixture(scope="module")
def recordings(tmp_path_factory) -> dict[str, Path]:
    """The small recordings, one folder each with an all-rock ground truth for the oracle."""
    root = tmp_path_factory.mktemp("inputs")
    out = {}
    for storage in ("mcap", "sqlite3", "ros1"):
        folder = root / storage
        folder.mkdir()
        write_truth(folder)
        write_bag(folder / ("drive.bag" if storage == "ros1" else "bag"), storage, n=N)
        out[storage] = folder
    out["no_odometry"] = root / "no_odometry"
    out["no_odometry"].mkdir()
    write_truth(out["no_odometry"])
    write_bag(out["no_odometry"] / "bag", "mcap", n=4, odometry=False)
    out["odometry_clock"] = root / "odometry_clock"
    out["odometry_clock"].mkdir()
    write_truth(out["odometry_clock"])
    write_bag(out["odometry_clock"] / "bag", "mcap", n=4, odom_clock_ns=1000 * 10**9)
    out["kitti_odometry"] = write_kitti_odometry(root / "kitti_odometry", n=6)
    out["kitti_raw"] = write_kitti_raw(root / "kitti_raw", n=6)
    return out


# ---- detection ------------------------------------------------------------------------------
def test_every_layout_is_detected_and_an_unknown_folder_gets_one_line(recordings, tmp_path, shared_data):
    expect = {
        recordings["mcap"]: ("rosbag2", "bag"),  # a folder holding bag/ and ground truth
        recordings["mcap"] / "bag": ("rosbag2", "bag"),
        recordings["sqlite3"] / "bag": ("rosbag2", "bag"),
        recordings["ros1"]: ("ros1", "drive.bag"),  # a folder holding one .bag
        recordings["ros1"] / "drive.bag": ("ros1", "drive.bag"),
        recordings["kitti_odometry"]: ("kitti_odometry", "00"),
        recordings["kitti_raw"]: ("kitti_raw", "2011_09_26_drive_0001_sync"),
        shared_data / "real/kitti/training": ("kitti_object", "training"),
        shared_data / "real/pjlab_lidar2camera/auto_calib": ("pjlab", "auto_calib"),
    }
    for path, (kind, name) in expect.items():
        found = detect_input(path)
        assert (found.kind, found.path.name) == (kind, name), path
    assert detect_input(recordings["mcap"]).truth == recordings["mcap"] / "ground_truth.json"
    assert detect_input(recordings["ros1"]).truth == recordings["ros1"] / "ground_truth.json"
    assert detect_input(recordings["mcap"] / "bag").name == "rosbag2 (MCAP)"
    assert detect_input(recordings["sqlite3"] / "bag").name == "rosbag2 (sqlite3)"

    (tmp_path / "photos").mkdir()
    (tmp_path / "photos" / "a.png").write_bytes(b"")
    with pytest.raises(UnknownInput) as refused:
        detect_input(tmp_path / "photos")
    text = str(refused.value)
    assert "\n" not in text and "a.png" in text
    for name in ("rosbag2", "ROS 1", "KITTI odometry", "KITTI raw", "KITTI object", "PJLab"):
        assert name in text, (name, text)
    with pytest.raises(UnknownInput, match="00 inside is a KITTI odometry sequence: give that"):
        detect_input(recordings["kitti_odometry"].parent)  # sequences/, not sequences/00
    result = explorer("run", "--input", str(tmp_path / "photos"), "--out", str(tmp_path / "out"))
    line = one_error(result)
    assert "looked for" in line and "KITTI object frames" in line and "a.png" in line


# ---- explorer run on each format -----------------------------------------------------------
def test_run_maps_each_bag_storage_alike(recordings, tmp_path):
    """rosbag2 MCAP, rosbag2 sqlite3 and a ROS 1 .bag (given as the file and as its folder) of
    the same drive: exit 0, every frame mapped, the same map, the wall one voxel thick."""
    maps = {}
    for name, path in (
        ("mcap", recordings["mcap"]),
        ("sqlite3", recordings["sqlite3"] / "bag"),
        ("ros1", recordings["ros1"] / "drive.bag"),
        ("ros1-folder", recordings["ros1"]),
    ):
        out = tmp_path / name
        result = explorer("run", "--input", str(path), "--out", str(out), "--quiet")
        assert result.returncode == 0, (name, result.stderr[-3000:])
        assert not error_lines(result)
        stats = json.loads((out / "stats.json").read_text())
        assert stats["frames"] == N and stats["frame_errors"] == {} and stats["input_damage"] is None, stats
        maps[name] = stats["counts"]["map_points"]
        x, spread, count = wall_spread(out / "map.pcd", above=0.2)
        assert abs(x - 6.0) < 0.05 and spread < 0.05 and count > 1000, (name, x, spread, count)
    assert len(set(maps.values())) == 1 and min(maps.values()) > 5000, maps
    assert json.loads((tmp_path / "ros1" / "stats.json").read_text())["input_format"] == "ROS 1 bag"


@pytest.mark.parametrize("layout", ["kitti_odometry", "kitti_raw"])
def test_run_maps_a_kitti_sequence_with_its_poses(recordings, layout, tiny_clipseg_bundle, tmp_path):
    """The odometry layout posed by poses/00.txt, the raw layout by its oxts: the wall stays one
    voxel thick in the map (a pose read wrongly would smear it over the 0.5 m driven)."""
    out = tmp_path / layout
    result = explorer(
        "run",
        "--input",
        str(recordings[layout]),
        "--out",
        str(out),
        "--quiet",
        "--segmenter",
        "clipseg",
        "--model",
        str(tiny_clipseg_bundle),
    )
    assert result.returncode == 0, result.stderr[-3000:]
    stats = json.loads((out / "stats.json").read_text())
    assert stats["frames"] == 6 and stats["frame_errors"] == {}, stats
    cloud = read_pcd(out / "map.pcd")
    floor = float(np.median(cloud["z"]))  # most points are floor
    _, spread, count = wall_spread(out / "map.pcd", above=floor + 0.3)
    assert spread < 0.05 and count > 1000, (spread, count)


@pytest.mark.parametrize("folder", ["real/kitti/training", "real/pjlab_lidar2camera/auto_calib"])
def test_run_reads_the_real_kitti_object_frames_and_pjlab_layout(shared_data, folder, tiny_clipseg_bundle, tmp_path):
    """The real KITTI object frames and PJLab layout go into `explorer run` as they are. Neither
    holds a pose: with `--odometry lidar` (the default here) the scans are placed by LiDAR
    odometry and mapped; with `--odometry topic` forced there is no pose source, and the run
    says so in one line naming the fix, with exit 2 and no map.pcd."""
    args = ["run", "--input", str(shared_data / folder), "--quiet", "--segmenter", "clipseg"]
    args += ["--model", str(tiny_clipseg_bundle)]
    out = tmp_path / "lidar"
    result = explorer(*args, "--out", str(out), "--odometry", "lidar")
    assert result.returncode == 0, result.stderr[-3000:]
    assert read_pcd(out / "map.pcd")["x"].size > 1000
    frames = 3 if "kitti" in folder else 1
    assert json.loads((out / "stats.json").read_text())["odometry"]["registered"] == frames
    out = tmp_path / "topic"
    line = one_error(explorer(*args, "--out", str(out), "--odometry", "topic"))
    assert "the recording has no odometry topic" in line and "use --odometry lidar" in line, line
    assert not (out / "map.pcd").exists() and not (out / "checkpoint").exists()


# ---- nothing mapped -------------------------------------------------------------------------
def test_a_run_that_maps_nothing_fails_with_one_line_and_no_map(recordings, tmp_path):
    """Odometry stamped by another clock than the sensors (1000 s later): the run uses the topic,
    no scan gets a pose, and the run says so in one line, exit 2, with no map, bundle or checkpoint."""
    out = tmp_path / "out"
    line = one_error(explorer("run", "--input", str(recordings["odometry_clock"]), "--out", str(out), "--quiet"))
    assert "nothing mapped: none of the 4 frames has a pose: the odometry on /wheel/odom spans 1001.000" in line
    assert "no scan's stamp falls inside it" in line, line
    fix = line.split(";", 1)[1]
    assert "--odometry lidar" in fix, line
    assert not (out / "map.pcd").exists() and not (out / "handover.msgpack").exists()
    assert not (out / "checkpoint").exists() and (out / "config.yaml").exists()


def test_a_bag_without_odometry_maps_only_on_lidar_odometry(recordings, tmp_path):
    """Without an odometry topic the default maps on LiDAR odometry; forcing the topic there
    fails in one line naming the cause and the fix, with no map."""
    out = tmp_path / "out"
    result = explorer("run", "--input", str(recordings["no_odometry"]), "--out", str(out), "--quiet")
    assert result.returncode == 0 and read_pcd(out / "map.pcd")["x"].size > 1000, result.stderr[-3000:]
    assert json.loads((out / "stats.json").read_text())["odometry"]["source"] == "lidar"
    out = tmp_path / "topic"
    args = ("run", "--input", str(recordings["no_odometry"]), "--out", str(out), "--quiet", "--odometry", "topic")
    line = one_error(explorer(*args))
    assert "the recording has no odometry topic" in line and "use --odometry lidar" in line, line
    assert not (out / "map.pcd").exists()
    # LiDAR odometry that registers nothing (no point within its range) is named, not advised.
    out = tmp_path / "refused"
    args = ("run", "--input", str(recordings["no_odometry"]), "--out", str(out), "--quiet")
    line = one_error(explorer(*args, "--set", "odometry.min_range_m=99"))
    assert "nothing mapped: LiDAR odometry registered none of the 4 scans (4 refused" in line, line
    assert "--odometry lidar" not in line and not (out / "map.pcd").exists()


# ---- damaged and truncated input ------------------------------------------------------------
@pytest.fixture(scope="module")
def big_bags(tmp_path_factory) -> dict[str, Path]:
    """40-frame bags of several 1 MiB chunks (about 7 MB), so damage leaves frames before it."""
    root = tmp_path_factory.mktemp("big")
    out = {}
    for storage in ("mcap", "sqlite3", "ros1"):
        folder = root / storage
        folder.mkdir()
        write_truth(folder)
        write_bag(folder / ("drive.bag" if storage == "ros1" else "bag"), storage, n=40, scale=4)
        out[storage] = folder
    return out


def _storage_file(folder: Path) -> Path:
    return next(p for pattern in ("*.bag", "bag/*.mcap", "bag/*.db3") for p in folder.glob(pattern))


@pytest.mark.parametrize("storage", ["mcap", "sqlite3", "ros1"])
@pytest.mark.parametrize("harm", ["overwritten", "truncated"])
def test_damaged_bag_is_read_up_to_the_damage(big_bags, storage, harm, tmp_path):
    """200 kB overwritten in the middle, or the file cut at 60 %: the frames before the damage
    are mapped and written, the damage is one line, exit 2."""
    folder = tmp_path / storage
    shutil.copytree(big_bags[storage], folder)
    file = _storage_file(folder)
    size = file.stat().st_size
    if harm == "overwritten":
        damage(file, size // 2, 200_000)
    else:
        truncate(file, int(size * 0.6))
    out = tmp_path / "out"
    line = one_error(explorer("run", "--input", str(folder), "--out", str(out), "--quiet"))
    assert line.startswith("explorer: error: input damaged: ") and "their map and bundle are in" in line
    stats = json.loads((out / "stats.json").read_text())
    assert 5 <= stats["frames"] < 40 and stats["input_damage"], stats
    assert f"; {stats['frames']} frames were read before it" in line
    assert read_pcd(out / "map.pcd")["x"].size > 1000
    info = explorer("bag-info", str(folder))
    assert "input damaged" in one_error(info) and "format: " in info.stdout


def test_damaged_kitti_frame_ends_the_reading_there(recordings, tiny_clipseg_bundle, tmp_path):
    seq = tmp_path / "sequences" / "00"
    shutil.copytree(recordings["kitti_odometry"].parent.parent, tmp_path, dirs_exist_ok=True)
    truncate(seq / "velodyne" / "000004.bin", 1000 * 16 + 7)  # not a whole number of points
    out = tmp_path / "out"
    args = ["--segmenter", "clipseg", "--model", str(tiny_clipseg_bundle), "--quiet"]
    line = one_error(explorer("run", "--input", str(seq), "--out", str(out), *args))
    assert "KITTI odometry sequence frame 4 (000004) is damaged" in line and "; 4 frames were read before it" in line, (
        line
    )
    assert json.loads((out / "stats.json").read_text())["frames"] == 4
    info = explorer("bag-info", str(seq))
    assert "frames: 4 whole" in info.stdout and "frame 4 (000004) is damaged" in one_error(info)


def test_damaged_pjlab_scan_is_one_line(shared_data, tiny_clipseg_bundle, tmp_path):
    folder = tmp_path / "pjlab"
    shutil.copytree(shared_data / "real/pjlab_lidar2camera/auto_calib", folder)
    truncate(folder / "calib.pcd", 3000)
    out = tmp_path / "out"
    args = ["--segmenter", "clipseg", "--model", str(tiny_clipseg_bundle), "--quiet"]
    line = one_error(explorer("run", "--input", str(folder), "--out", str(out), *args))
    assert "nothing mapped" in line and "PJLab frame is damaged" in line, line
    assert not (out / "map.pcd").exists()


# ---- bag-info -------------------------------------------------------------------------------
def test_bag_info_says_what_was_found_and_used_for_every_format(recordings, shared_data):
    from typer.testing import CliRunner

    from explorer.cli import app

    runner = CliRunner()
    expect = {
        recordings["mcap"]: ["format: simulator output, rosbag2 (MCAP)", "posed by odometry topic /wheel/odom"],
        recordings["sqlite3"] / "bag": ["format: rosbag2 (sqlite3)", "cloud: /velo/points"],
        recordings["ros1"]: ["format: ROS 1 bag", "image: /front/image (sensor_msgs/msg/Image, 64x48, plumb_bob)"],
        recordings["no_odometry"]: [
            "poses: none",
            "posed by LiDAR odometry (KISS-ICP): the recording has no pose (the bag has no nav_msgs/Odometry topic",
        ],
        recordings["kitti_odometry"]: [
            "format: KITTI odometry sequence",
            "posed by ground-truth poses",
            "frames: 6 whole",
        ],
        recordings["kitti_raw"]: [
            "format: KITTI raw drive",
            "posed by oxts/data/ GPS/IMU poses (6)",
            "frames: 6 whole",
        ],
        shared_data / "real/kitti/training": ["format: KITTI object frames", "no pose", "frames: 3 whole"],
        shared_data / "real/pjlab_lidar2camera/auto_calib": ["format: PJLab", "calib.pcd", "frames: 1 read"],
    }
    for path, words in expect.items():
        result = runner.invoke(app, ["bag-info", str(path)])
        assert result.exit_code == 0, (path, result.output)
        for word in words:
            assert word in result.output, (word, result.output)
    table = runner.invoke(app, ["bag-info", str(recordings["ros1"])]).output.split("\n\n")[0].splitlines()
    rows = {line.split()[0]: line.split() for line in table[1:]}
    assert rows["/velo/points"][1:3] == ["sensor_msgs/msg/PointCloud2", str(N)]
    assert rows["/wheel/odom"][2] == str(2 * N)


def test_the_perceive_node_replays_every_format(recordings):
    """`explorer node perceive --input` / `explorer serve --input` replay through the same opener."""
    import threading

    from explorer.config import load_config
    from explorer.nodes.perceive import _bag_frames

    config = load_config(overrides=["nodes.replay_rate=0"])
    for path, n in ((recordings["ros1"] / "drive.bag", N), (recordings["kitti_raw"], 6)):
        frames = list(_bag_frames(config, path, threading.Event()))
        assert len(frames) == n and all(f.T_world_lidar is not None for f in frames), path


@pytest.mark.parametrize("storage", ["mcap", "sqlite3", "ros1"])
def test_the_front_to_back_reader_reads_a_whole_bag_as_rosbags_does(recordings, storage):
    """explorer.datasets.salvage on an undamaged bag: every message rosbags reads by the index,
    the same bytes, in time order (the writer's order), and no damage."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    from explorer.datasets.salvage import salvage_reader

    path = recordings[storage] / ("drive.bag" if storage == "ros1" else "bag")
    with AnyReader([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as reader:
        indexed = [(c.topic, t, bytes(raw)) for c, t, raw in reader.messages()]
        types = {c.topic: c.msgtype for c in reader.connections}
    salvaged = salvage_reader(path)
    walked = [(c.topic, t, bytes(raw)) for c, t, raw in salvaged.messages()]
    assert salvaged.damage is None
    assert {c.topic: c.msgtype for c in salvaged.connections} == types
    assert sorted(walked) == sorted(indexed) and len(walked) == 1 + N * 6  # tf_static; 2 odometry, 4 sensor a frame
    assert [t for _, t, _ in walked] == sorted(t for _, t, _ in walked)
    info = next(raw for topic, _, raw in walked if topic == "/front/camera_info")
    assert salvaged.deserialize(info, types["/front/camera_info"]).width == 64


@pytest.mark.slow
def test_serve_replays_a_damaged_bag_up_to_the_damage_and_exits_2(big_bags, tmp_path, supervisor):
    """`explorer serve` on the MCAP bag with 200 kB overwritten: the Explorer's processes map and
    hand over the frames before the damage, the Inspector gets the bundle, and serve ends with
    the damage line and exit 2 (not 0)."""
    from ports import free_port

    from explorer.mission import Mission

    folder = tmp_path / "mcap"
    shutil.copytree(big_bags["mcap"], folder)
    file = _storage_file(folder)
    damage(file, file.stat().st_size // 2, 200_000)
    state, inspector_out = tmp_path / "state", tmp_path / "inspector"
    inspector_out.mkdir()
    mission = Mission("m-damaged", f"tcp/127.0.0.1:{free_port()}", state, logs=tmp_path, cwd=ROOT)
    mission.inspector(inspector_out).start(supervisor)
    serve = mission.serve(folder, 0, exit_when_acked="inspector-1", timeout_s=240)
    try:
        served = subprocess.run(serve.cmd, cwd=ROOT, capture_output=True, text=True, timeout=330)
    finally:
        supervisor.stop("inspector")
    assert served.returncode == 2, (served.returncode, served.stderr[-3000:])
    assert "Traceback" not in served.stderr
    assert served.stderr.strip().splitlines()[-1].startswith("explorer: error: input damaged: the replay of ")
    perceive = json.loads((state / "stats" / "perceive.json").read_text())
    mapper = json.loads((state / "stats" / "map.json").read_text())
    assert perceive["errors"] == {"input_damaged": 1}, perceive
    assert 5 <= mapper["frames"] < 40, mapper
    assert (state / "handover" / "latest_bundle.msgpack").is_file()


def test_serve_on_input_that_maps_nothing_ends_at_once_with_one_line(recordings, tmp_path):
    """`explorer serve` whose replay gives the map no scan (odometry in another clock): it ends
    as soon as perceive's replay is over, with one line and exit 2, not at its timeout."""
    from ports import free_port

    from explorer.mission import Mission

    mission = Mission("m-nothing", f"tcp/127.0.0.1:{free_port()}", tmp_path / "state", logs=tmp_path, cwd=ROOT)
    serve = mission.serve(recordings["odometry_clock"], 0, timeout_s=300)
    served = subprocess.run(serve.cmd, cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert served.returncode == 2, (served.returncode, served.stderr[-3000:])
    assert "Traceback" not in served.stderr
    last = served.stderr.strip().splitlines()[-1]
    assert last.startswith("explorer: error: nothing mapped: perceive's replay sent no scan: every frame was refused")
    assert not (tmp_path / "state" / "handover" / "latest_bundle.msgpack").exists()
