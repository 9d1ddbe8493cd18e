"""Bounded map-node state and the incremental checkpoint, on a synthetic drift driven back and
forth: what the state holds after 50 and 500 scans of the same surface, which checkpoint files
a save writes, a crash in the middle of a save, and resume == undisturbed."""

from __future__ import annotations

import io
import json

import numpy as np
import pytest

from explorer import map_checkpoint
from explorer.config import TrackConfig, load_config
from explorer.locate.project import AUGMENTED_CLOUD_DTYPE
from explorer.map_stats import (
    CONFIDENCE_BINS,
    CondensationTrace,
    confidence_counts,
    histogram_from_counts,
)
from explorer.pipeline import Mapping, PerceivedScan, StageTimes

CONFIG = load_config(None, ["model.ransac_backend=numpy"])
DRIFT_M = 40.0  # four 10 m handover tiles along x
VEINS_X = np.arange(2.5, DRIFT_M, 5.0)  # one 0.6 x 0.3 m vein every 5 m on the wall


def robot_x(index: int) -> float:
    """Back and forth along the drift, 1 m per scan: 35 positions per pass."""
    k = index % 68
    return 3.0 + (k if k < 35 else 68 - k)


def drift_scan(index: int, x_robot: float | None = None, wall_top_m: float = 3.0) -> PerceivedScan:
    """The wall y = 2.01 seen from (x_robot, 0, 1) over +-3 m: a fixed grid of points offset
    from the 5 cm voxel boundaries (the same world points every time), veins labelled."""
    x_robot = robot_x(index) if x_robot is None else x_robot
    x, z = (
        g.ravel()
        for g in np.meshgrid(np.arange(-3.0, 3.0, 0.06) + 0.013 + np.round(x_robot), np.arange(0.013, wall_top_m, 0.06))
    )
    world = np.c_[x, np.full(x.size, 2.01), z]
    T = np.eye(4)
    T[:3, 3] = [x_robot, 0.0, 1.0]
    cloud = np.zeros(x.size, AUGMENTED_CLOUD_DTYPE)
    cloud["x"], cloud["y"], cloud["z"] = (world - T[:3, 3]).T
    cloud["c"] = 0.02
    for instance, vx in enumerate(VEINS_X, start=1):
        vein = (np.abs(x - vx) <= 0.3) & (np.abs(z - 1.5) <= 0.15)
        cloud["L"][vein], cloud["S"][vein], cloud["c"][vein] = 1, instance, 0.6
    pick = np.random.default_rng(index).choice(x.size, 500, replace=False)
    samples = np.stack([cloud["c"][pick], cloud["L"][pick] > 0], axis=1).astype(np.float64)
    return PerceivedScan(index, 1000 * (index + 1), T, cloud, np.ones(x.size, bool), samples, {"see": 0.01})


def npz_bytes(arrays: dict[str, np.ndarray]) -> int:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return len(buf.getvalue())


def folder_bytes(folder) -> int:
    return sum(p.stat().st_size for p in folder.iterdir())


@pytest.fixture(scope="module")
def long_run():
    """(state after 50 scans, after 500, the mapping at 500)."""
    mapping = Mapping(CONFIG, CONFIG.nodes.map_voxel_m)
    snapshots = {}
    for index in range(500):
        mapping.integrate(drift_scan(index))
        if index + 1 in (50, 500):
            snapshots[index + 1] = {k: v.copy() for k, v in mapping.state().items()}
    return snapshots[50], snapshots[500], mapping


def test_state_does_not_grow_with_scans_over_the_same_surface(long_run):
    s50, s500, mapping = long_run
    # Same surface: the same voxels and deposit points, tile revisions frozen after the first pass.
    np.testing.assert_array_equal(s50["world_keys"], s500["world_keys"])
    np.testing.assert_array_equal(s50["world_tiles"], s500["world_tiles"])
    assert len(s50["boxes_points"]) == len(s500["boxes_points"]) > 0
    assert len(mapping.deposit_map) == len(VEINS_X)
    # Fixed-size parts: Fig. 5a counts, the trace (<= its capacity + the latest row), the
    # sensor samples per box (<= max_sensor_positions).
    assert s50["confidence_counts"].shape == s500["confidence_counts"].shape == (CONFIDENCE_BINS, 2)
    assert s500["confidence_counts"].sum() == 500 * 500 and s50["confidence_counts"].sum() == 50 * 500
    assert len(s500["trace_frame"]) <= mapping.trace.capacity + 1
    assert all(
        b.sensor_positions.shape[0] <= CONFIG.track.max_sensor_positions for b in mapping.deposit_map.iter_boxes()
    )
    # So the whole state after 500 scans exceeds that after 50 by at most the growth those bounds
    # allow (trace rows of 4 int64, sensor samples of 3 float64), not by scan count.
    bound = (mapping.trace.capacity + 1) * 32 + len(VEINS_X) * CONFIG.track.max_sensor_positions * 24
    assert npz_bytes(s500) - npz_bytes(s50) <= bound
    # The core (everything but tiles and boxes) is small and fixed: the old design kept 2,000
    # float64 pairs per scan here (16 MB after 500 scans).
    assert npz_bytes(mapping.core_state()) < 100_000
    # Stage times: fixed-size too, with the count of every scan.
    assert mapping.stage_seconds["see"].n == 500 and mapping.stage_seconds["track"].counts.shape == (360,)


def test_trace_keeps_a_bounded_even_spread_and_the_latest_row():
    trace = CondensationTrace(capacity=16)
    for f in range(1000):
        trace.append(f, 10 * f, f // 10, f // 100)
    assert len(trace) <= 17 and trace.frame[-1] == 999 and trace.frame[0] == 0
    assert all(f % trace.stride == 0 for f in trace.frame[:-1]) and trace.stride == 128 and len(trace) >= 16 // 2
    again = CondensationTrace.from_arrays(trace.to_arrays())
    for k in CondensationTrace.COLUMNS:
        assert getattr(again, k) == getattr(trace, k)
    again.append(1000, 0, 0, 0)
    trace.append(1000, 0, 0, 0)
    assert again.frame == trace.frame


def test_confidence_counts_rebin_to_the_plotted_histogram():
    from explorer.evaluate import confidence_histogram

    rng = np.random.default_rng(0)
    c = np.r_[rng.uniform(0, 1, 5000), 0.0, 1.0, 0.35]
    m = rng.uniform(size=c.size) < 0.3
    h = histogram_from_counts(confidence_counts(c, m), tau=0.35, bins=50)
    ref = confidence_histogram(c, m, tau=0.35, bins=50)
    np.testing.assert_array_equal(h["mineral"] + h["rock"], ref["mineral"] + ref["rock"])
    assert h["mineral"].sum() == m.sum() and h["rock"].sum() == (~m).sum()
    np.testing.assert_array_equal(h["mineral"], ref["mineral"])


def test_stage_times_quantiles_within_a_bin():
    t = StageTimes()
    values = np.random.default_rng(1).lognormal(np.log(0.05), 0.5, 10_000)
    for v in values:
        t.add(v)
    for q in (0.5, 0.95):
        assert t.quantile(q) == pytest.approx(np.quantile(values, q), rel=0.035)
    assert t.n == 10_000 and t.mean() == pytest.approx(values.mean())
    # A window: the times added after a copy.
    earlier = t.copy()
    for v in values[:1000] * 10:
        t.add(v)
    window = t.since(earlier)
    assert window.n == 1000 and window.quantile(0.5) == pytest.approx(10 * np.quantile(values[:1000], 0.5), rel=0.035)


def test_checkpoint_writes_only_changed_tiles_and_boxes(tmp_path):
    folder = tmp_path / "checkpoint"
    mapping = Mapping(CONFIG, CONFIG.nodes.map_voxel_m)
    for index in range(35):  # one pass: all four tiles, all veins
        mapping.integrate(drift_scan(index))
    first = map_checkpoint.save(folder, mapping, "d", {})
    assert first.tiles_written == mapping.world_map.n_tiles == 4 and first.box_shards_written == 4
    full_size = folder_bytes(folder)
    # Same surface again, robot near x = 5 (tile 0 only; veins at 2.5 and 7.5 seen): no tile
    # changes, only the shard of the boxes it saw is rewritten.
    for index in range(35, 40):
        mapping.integrate(drift_scan(index, x_robot=5.0))
    again = map_checkpoint.save(folder, mapping, "d", {})
    assert again.tiles_written == 0 and again.box_shards_written == 1
    manifest = json.loads((folder / "manifest.json").read_text())
    assert again.bytes_written < first.bytes_written / 4
    # New surface above the wall's top in tile (0, 0, 0) only: that tile alone is rewritten.
    mapping.integrate(drift_scan(40, x_robot=5.0, wall_top_m=3.5))
    assert mapping.world_map.changed_since(
        {t: e["revision"] for t, e in ((tuple(int(v) for v in k.split("_")), e) for k, e in manifest["tiles"].items())}
    ) == [(0, 0, 0)]
    added = len(mapping.world_map.added_since_saved((0, 0, 0)))
    third = map_checkpoint.save(folder, mapping, "d", {})
    # ... as a delta of just the new voxels (a 128-byte .npy header and 8 bytes a key)
    assert third.tiles_written == third.tile_deltas_written == 1 and 0 < added and third.tile_bytes == 128 + 8 * added
    assert third.files_deleted >= 1  # the old core
    names = sorted(p.name for p in folder.iterdir())
    assert len(names) == 4 + 1 + 4 + 2 and not any(n.startswith(".") for n in names)
    restored = Mapping(CONFIG, CONFIG.nodes.map_voxel_m)
    map_checkpoint.load(folder, restored, "d")
    assert_same_state(mapping, restored)
    # Files stay bounded whatever the scan count: per tile a base and at most MAX_DELTAS deltas.
    for index in range(41, 200):
        mapping.integrate(drift_scan(index))
        if index % 20 == 0:
            map_checkpoint.save(folder, mapping, "d", {})
    map_checkpoint.save(folder, mapping, "d", {})
    manifest = json.loads((folder / "manifest.json").read_text())
    assert all(1 <= len(t["files"]) <= 1 + map_checkpoint.MAX_DELTAS for t in manifest["tiles"].values())
    assert (
        len(list(folder.iterdir())) <= 4 * (1 + map_checkpoint.MAX_DELTAS) + 4 + 2
        and folder_bytes(folder) < full_size * 2.2
    )
    restored = Mapping(CONFIG, CONFIG.nodes.map_voxel_m)
    map_checkpoint.load(folder, restored, "d")
    assert_same_state(mapping, restored)


def test_a_revisit_checkpoints_the_new_voxels_not_the_tiles(tmp_path):
    """Scans over mapped drift add few voxels to big tiles: the checkpoint writes deltas of those
    voxels, far fewer bytes than the tiles; a delta chain that would outgrow its base becomes
    a new base; what is restored equals what was saved."""
    folder = tmp_path / "checkpoint"
    mapping = Mapping(CONFIG, CONFIG.nodes.map_voxel_m)
    for index in range(35):
        mapping.integrate(drift_scan(index))
    map_checkpoint.save(folder, mapping, "d", {})
    tile_bytes = sum(8 * len(mapping.world_map.tile_keys(t)) for t in mapping.world_map.tiles())
    written = []
    for index in range(35, 60):  # the second pass, a little higher: a few new voxels per tile
        mapping.integrate(drift_scan(index, wall_top_m=3.0 + 0.01 * (index - 34)))
        written.append(map_checkpoint.save(folder, mapping, "d", {}))
    deltas = [w for w in written if w.tile_deltas_written]
    assert deltas and sum(w.tile_bytes for w in written) < tile_bytes
    manifest = json.loads((folder / "manifest.json").read_text())
    for entry in manifest["tiles"].values():
        base, *rest = entry["files"]
        assert (
            sum(f["voxels"] for f in rest) < base["voxels"]
            and base["voxels"] + sum(f["voxels"] for f in rest) == entry["voxels"]
        )
    restored = Mapping(CONFIG, CONFIG.nodes.map_voxel_m)
    map_checkpoint.load(folder, restored, "d")
    assert_same_state(mapping, restored)


def run_with_kill(folder, n_scans: int, kill_at: int, every: int = 5) -> Mapping:
    """Integrate, checkpointing every `every` scans; at `kill_at` the process 'dies' (the
    object is dropped); a fresh Mapping restores and goes on to n_scans."""
    digest = "digest"
    mapping = Mapping(CONFIG, CONFIG.nodes.map_voxel_m)
    for index in range(kill_at):
        mapping.integrate(drift_scan(index))
        if mapping.frames_done % every == 0:
            map_checkpoint.save(folder, mapping, digest, {"at": mapping.frames_done})
    resumed = Mapping(CONFIG, CONFIG.nodes.map_voxel_m)
    meta = map_checkpoint.load(folder, resumed, digest)
    assert meta == {"at": resumed.frames_done} and resumed.frames_done == (kill_at // every) * every
    for index in range(resumed.frames_done, n_scans):
        resumed.integrate(drift_scan(index))
        if resumed.frames_done % every == 0:
            map_checkpoint.save(folder, resumed, digest, {"at": resumed.frames_done})
    return resumed


def assert_same_state(a: Mapping, b: Mapping) -> None:
    sa, sb = a.state(), b.state()
    assert sa.keys() == sb.keys()
    for k in sa:
        np.testing.assert_array_equal(sa[k], sb[k], err_msg=k)
    assert dict(a.world_map.revisions) == dict(b.world_map.revisions)


def test_resume_from_incremental_checkpoint_equals_the_undisturbed_run(tmp_path):
    undisturbed = Mapping(CONFIG, CONFIG.nodes.map_voxel_m)
    for index in range(80):
        undisturbed.integrate(drift_scan(index))
    resumed = run_with_kill(tmp_path / "checkpoint", 80, kill_at=47)
    assert_same_state(undisturbed, resumed)
    # A restore of the final checkpoint is the final state again.
    again = Mapping(CONFIG, CONFIG.nodes.map_voxel_m)
    map_checkpoint.load(tmp_path / "checkpoint", again, "digest")
    assert_same_state(resumed, again)
    pa, pb = undisturbed.polygons(), resumed.polygons()
    assert len(pa) == len(pb) == len(VEINS_X)
    for p, q in zip(pa, pb, strict=True):
        np.testing.assert_array_equal(p.corners, q.corners)


def test_a_crash_in_the_middle_of_a_save_leaves_the_previous_checkpoint(tmp_path, monkeypatch):
    folder = tmp_path / "checkpoint"
    mapping = Mapping(CONFIG, CONFIG.nodes.map_voxel_m)
    for index in range(20):
        mapping.integrate(drift_scan(index))
    map_checkpoint.save(folder, mapping, "d", {"at": 20})
    before = {p.name: p.read_bytes() for p in folder.iterdir()}
    for index in range(20, 40):
        mapping.integrate(drift_scan(index))

    def die(path, data):
        raise OSError("killed before the manifest was replaced")

    monkeypatch.setattr(map_checkpoint, "write_atomic", die)
    with pytest.raises(OSError):
        map_checkpoint.save(folder, mapping, "d", {"at": 40})
    # Every file of the old checkpoint is as it was (the new ones lie beside them, unreferenced).
    assert all((folder / name).read_bytes() == data for name, data in before.items())
    assert len(list(folder.iterdir())) > len(before)
    restored = Mapping(CONFIG, CONFIG.nodes.map_voxel_m)
    assert map_checkpoint.load(folder, restored, "d") == {"at": 20} and restored.frames_done == 20
    monkeypatch.undo()
    # The next save from the restored map completes and sweeps the orphans.
    for index in range(20, 40):
        restored.integrate(drift_scan(index))
    map_checkpoint.save(folder, restored, "d", {"at": 40})
    assert_same_state(mapping, restored)
    assert len(list(folder.iterdir())) == 2 + restored.world_map.n_tiles + len(
        json.loads((folder / "manifest.json").read_text())["box_shards"]
    )


def _other(value):
    """A valid value of the same type that differs."""
    if isinstance(value, bool):
        return not value
    if isinstance(value, int):
        return value + 1
    return value * 2 + 0.125


def test_config_digest_follows_every_track_field_added_or_changed():
    """The digest is derived from the sections themselves: changing any Track field (but the
    runtime-only checkpoint interval), or adding one, refuses an old checkpoint."""
    digest = map_checkpoint.config_digest
    base = digest(CONFIG)
    for name in TrackConfig.model_fields:
        track = CONFIG.track.model_copy(update={name: _other(getattr(CONFIG.track, name))})
        changed = digest(CONFIG.model_copy(update={"track": track}))
        if name in map_checkpoint.RUNTIME_ONLY["track"]:
            assert changed == base, name
        else:
            assert changed != base, name

    class NewTrack(TrackConfig):
        new_knob: float = 1.0  # a field nobody listed anywhere

    assert digest(CONFIG.model_copy(update={"track": NewTrack(**CONFIG.track.model_dump())})) != base
    assert digest(load_config(None, ["model.ransac_backend=numpy", "see.tau=0.4"])) != base
    assert digest(load_config(None, ["model.ransac_backend=numpy", "nodes.map_voxel_m=0.1"])) != base
    # What acts on the map, not in it, may change between a save and its restore.
    same = [
        "model.ransac_backend=open3d",
        "plan.area_linkage_m=7",
        "nodes.endpoint=tcp/127.0.0.1:9999",
        "track.checkpoint_every_frames=3",
    ]
    assert digest(load_config(None, same)) == base


def test_foreign_old_and_corrupt_checkpoints_are_refused_clearly(tmp_path):
    mapping = Mapping(CONFIG, CONFIG.nodes.map_voxel_m)
    for index in range(10):
        mapping.integrate(drift_scan(index))
    folder = tmp_path / "checkpoint"
    map_checkpoint.save(folder, mapping, "d", {})
    with pytest.raises(map_checkpoint.CheckpointError, match="another config"):
        map_checkpoint.load(folder, Mapping(CONFIG), "other")
    tile = next(folder.glob("tile-*"))
    tile.write_bytes(tile.read_bytes()[:-8] + b"\0" * 8)
    fresh = Mapping(CONFIG)
    with pytest.raises(map_checkpoint.CheckpointError, match="corrupt"):
        map_checkpoint.load(folder, fresh, "d")
    assert fresh.frames_done == 0 and len(fresh.world_map) == 0  # nothing half-restored
    manifest = json.loads((folder / "manifest.json").read_text())
    (folder / "manifest.json").write_text(json.dumps({**manifest, "version": 99}))
    with pytest.raises(map_checkpoint.CheckpointError, match="version 99"):
        map_checkpoint.load(folder, fresh, "d")
    old = tmp_path / "old" / "checkpoint.npz"
    old.parent.mkdir()
    np.savez(old, counters=np.zeros(3))
    with pytest.raises(map_checkpoint.CheckpointError, match="single-file checkpoint of an older version"):
        map_checkpoint.load(tmp_path / "old" / "checkpoint", fresh, "d")
    assert map_checkpoint.load(tmp_path / "none", fresh, "d") is None


def test_state_bytes_per_voxel_and_per_deposit(long_run):
    """The figures docs/architecture.md quotes (printed with -s): checkpoint bytes per map voxel
    and per deposit box point, and the in-memory key bytes per voxel."""
    _, s500, mapping = long_run
    voxels, box_points = len(mapping.world_map), len(s500["boxes_points"])
    assert mapping.world_map.state_bytes() == 8 * voxels
    per_box_point = npz_bytes({k: v for k, v in s500.items() if k.startswith("boxes_")}) / box_points
    print(
        f"voxels {voxels}, map key bytes/voxel {mapping.world_map.state_bytes() / voxels:.1f}, "
        f"deposit boxes {len(mapping.deposit_map)}, box points {box_points}, checkpoint bytes/box point {per_box_point:.1f}, "
        f"core bytes {npz_bytes(mapping.core_state())}"
    )
    assert per_box_point < 64


def test_a_save_deletes_what_the_last_manifest_named_and_the_folder_walk_sweeps_the_rest(tmp_path, monkeypatch):
    """Between full sweeps a save deletes exactly the files the previous manifest named and its
    own does not (no walk of the folder, whose thousands of files would make every save follow
    the map's size); a file no manifest names (left by a crashed save) goes at the next full
    sweep, every FULL_SWEEP_EVERY saves, and the folder then holds exactly what the manifest names."""
    monkeypatch.setattr(map_checkpoint, "FULL_SWEEP_EVERY", 4)
    folder = tmp_path / "checkpoint"
    mapping = Mapping(CONFIG, CONFIG.nodes.map_voxel_m)

    def named() -> set[str]:
        return map_checkpoint._referenced(json.loads((folder / "manifest.json").read_text()))

    for index in range(20):
        mapping.integrate(drift_scan(index))
    map_checkpoint.save(folder, mapping, "d", {})  # serial 1: no lineage, a full sweep
    orphan = folder / "tile-9_9_9-r1-s7.npy"
    orphan.write_bytes(b"left by a crashed save")
    walked = []
    real_iterdir = type(folder).iterdir
    monkeypatch.setattr(type(folder), "iterdir", lambda self: walked.append(self.name) or real_iterdir(self))
    for serial in (2, 3):
        before = named()
        mapping.integrate(drift_scan(20 + serial, wall_top_m=3.0 + 0.2 * serial))
        report = map_checkpoint.save(folder, mapping, "d", {})
        gone = before - named()
        assert report.files_deleted == len(gone) >= 1  # the previous core at least
        assert not any((folder / name).exists() for name in gone) and orphan.exists()
    assert walked == []  # no save of the same lineage walked the folder
    mapping.integrate(drift_scan(30, wall_top_m=4.0))
    map_checkpoint.save(folder, mapping, "d", {})  # serial 4: a full sweep
    assert walked == ["checkpoint"] and not orphan.exists()
    assert {p.name for p in real_iterdir(folder)} == named()
