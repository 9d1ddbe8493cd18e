"""Hostile and broken input to the pipeline halves and the map node, as pure functions: every
fault is a typed error (PipelineError, a ValueError) or a counted skip, never a crash, and a
rejected scan leaves the persistent map exactly as it was."""

from __future__ import annotations

import numpy as np
import pytest

from explorer.camera import CameraModel
from explorer.config import load_config
from explorer.frames import CameraImage, LidarCloud, SensorFrame
from explorer.nodes.map_core import MapCore
from explorer.nodes.mapper import MapNode
from explorer.nodes.outputs import Ask
from explorer.nodes.perceive_core import scan_messages
from explorer.pipeline import Mapping, PerceivedScan, Perception, PipelineError
from schema import codec

# lidar (x forward, y left, z up) -> camera optical (x right, y down, z forward)
T_CAMERA_LIDAR = np.array([[0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0], [0, 0, 0, 1]], float)
CAMERA = CameraModel(width=64, height=48, K=np.array([[40.0, 0, 32], [0, 40.0, 24], [0, 0, 1]]))


class ConstantSegmenter:
    """Every pixel gets the same confidence for every prompt: 0 = an empty mask, 1 = all mineral."""

    name = "constant"

    def __init__(self, value: float):
        self.value = value

    def segment(self, image, prompts):
        return np.full((len(prompts), *image.shape[:2]), self.value, np.float32)


def wall(n: int = 40, x: float = 5.0) -> np.ndarray:
    y, z = np.meshgrid(np.linspace(-1.5, 1.5, n), np.linspace(-1.0, 1.0, n))
    return np.stack([np.full(y.size, x), y.ravel(), z.ravel()], axis=1).astype(np.float32)


def frame(
    stamp_ns: int = 1_000,
    points: np.ndarray | None = None,
    image: np.ndarray | None = None,
    pose: np.ndarray | None = None,
    extrinsic: np.ndarray | None = T_CAMERA_LIDAR,
) -> SensorFrame:
    image = np.full((48, 64, 3), 90, np.uint8) if image is None else image
    return SensorFrame(
        image=CameraImage(stamp_ns, image, CAMERA),
        cloud=LidarCloud(stamp_ns, wall() if points is None else points),
        T_camera_lidar=extrinsic,
        T_world_lidar=np.eye(4) if pose is None else pose,
    )


@pytest.fixture(scope="module")
def config():
    return load_config(None, ["model.ransac_backend=numpy"])


def perceive(config, f: SensorFrame, value: float = 1.0, index: int = 0) -> PerceivedScan:
    return Perception(config, ConstantSegmenter(value)).perceive(f, index)


def snapshot(mapping: Mapping) -> dict[str, np.ndarray]:
    return {k: v.copy() for k, v in mapping.state().items()}


def assert_unchanged(before: dict, mapping: Mapping) -> None:
    after = mapping.state()
    assert before.keys() == after.keys()
    for key in before:
        np.testing.assert_array_equal(before[key], after[key], err_msg=key)


# -- Perception ------------------------------------------------------------------------------
def test_nan_and_inf_points_are_dropped_before_projection(config):
    points = wall()
    points[::7] = np.nan
    points[3::11, 1] = np.inf
    scan = perceive(config, frame(points=points))
    finite = np.all(np.isfinite(points), axis=1)
    assert len(scan.cloud) == int(finite.sum())
    assert np.all(np.isfinite(np.stack([scan.cloud["x"], scan.cloud["y"], scan.cloud["z"]], axis=1)))


@pytest.mark.parametrize("value, mineral", [(0.0, False), (1.0, True)], ids=["empty-mask", "all-mineral"])
def test_empty_and_all_mineral_masks_map_without_error(config, value, mineral):
    mapping = Mapping(config, 0.05)
    scan = perceive(config, frame(), value)
    assert bool(np.any(scan.cloud["L"] > 0)) == mineral
    mapping.integrate(scan)
    assert mapping.frames_done == 1 and len(mapping.world_map.points()) > 0
    assert (len(mapping.deposit_map) > 0) == mineral
    mapping.scene_graph(mapping.polygons(), mine_id="m")  # Model + Plan take either


@pytest.mark.parametrize(
    "bad, match",
    [
        (dict(image=np.zeros((40, 64, 3), np.uint8)), "contradicts the calibration"),
        (dict(image=np.zeros((48, 64), np.uint8)), "contradicts the calibration"),
        (dict(image=np.zeros((48, 64, 3), np.float32)), "contradicts the calibration"),
        (dict(extrinsic=None), "no camera-LiDAR extrinsic"),
        (dict(extrinsic=np.full((4, 4), np.nan)), "T_camera_lidar must be a finite"),
        (dict(extrinsic=np.eye(4) * 2), "T_camera_lidar is not a rigid"),
        (dict(pose=np.full((4, 4), np.inf)), "T_world_lidar must be a finite"),
        (dict(pose=np.diag([1.0, 1.0, -1.0, 1.0])), "T_world_lidar is not a rigid"),
        (dict(points=np.zeros((10, 2), np.float32)), "must be \\(N, 3\\)"),
    ],
    ids=[
        "short-image",
        "grey-image",
        "float-image",
        "no-extrinsic",
        "nan-extrinsic",
        "scaled-extrinsic",
        "inf-pose",
        "mirror-pose",
        "2d-points",
    ],
)
def test_perception_refuses_broken_frames_with_a_typed_error(config, bad, match):
    with pytest.raises(PipelineError, match=match):
        perceive(config, frame(**bad))


def test_no_pose_is_a_typed_error(config):
    f = frame()
    f.T_world_lidar = None
    with pytest.raises(PipelineError, match="no odometry pose"):
        perceive(config, f)


# -- Mapping ---------------------------------------------------------------------------------
def _broken(scan: PerceivedScan, what: str) -> PerceivedScan:
    cloud = scan.cloud.copy()
    T = scan.T_world_lidar.copy()
    in_image = scan.in_image
    if what == "nan":
        cloud["x"][5] = np.nan
    elif what == "inf":
        cloud["z"][-1] = -np.inf
    elif what == "label":
        cloud["L"][0] = 99
    elif what == "negative-label":
        cloud["L"][0] = -1
    elif what == "instance":
        cloud["S"][0] = -4
    elif what == "confidence":
        cloud["c"][0] = 7.0
    elif what == "pose":
        T[:3, :3] *= 3
    elif what == "far":
        T[0, 3] = 1e9
    elif what == "in_image":
        in_image = in_image[:-1]
    elif what == "dtype":
        cloud = np.zeros(len(cloud), [("x", "f8")])
    return PerceivedScan(scan.index, scan.stamp_ns, T, cloud, in_image, scan.confidence_samples, {})


@pytest.mark.parametrize(
    "what", ["nan", "inf", "label", "negative-label", "instance", "confidence", "pose", "far", "in_image", "dtype"]
)
def test_a_rejected_scan_leaves_the_map_untouched(config, what):
    mapping = Mapping(config, 0.05)
    good = perceive(config, frame(stamp_ns=1_000))
    mapping.integrate(good)
    before = snapshot(mapping)
    nxt = perceive(config, frame(stamp_ns=2_000, points=wall(x=6.0)), index=1)
    with pytest.raises(PipelineError):
        mapping.integrate(_broken(nxt, what))
    assert_unchanged(before, mapping)
    mapping.integrate(nxt)  # the node goes on with the next good scan
    assert mapping.frames_done == 2


# -- the map node's message handling (its core, no Zenoh: pairing and integration) ---------------
def _core(config) -> MapCore:
    """A map core on a stopped clock: nothing is published for being idle."""
    return MapCore(config, clock=lambda: 0.0)


@pytest.fixture
def node(config, tmp_path):
    cfg = config.model_copy(update={"nodes": config.nodes.model_copy(update={"state_dir": tmp_path})})
    return _core(cfg)


def _offer(core: MapCore, item, now: float, asked: list | None = None) -> int:
    """One (seq, message) in at `now`; how many scans it let in (questions into `asked`)."""
    before = core.mapping.frames_done
    out = core.take(*item, now=now)
    if asked is not None:
        asked += [(now, o.fields["seq"]) for o in out if isinstance(o, Ask)]
    return core.mapping.frames_done - before


def _drain(core: MapCore, now: float, asked: list | None = None) -> int:
    """The core's clock ticks at `now`; how many scans it let in (questions into `asked`)."""
    before = core.mapping.frames_done
    out = core.tick(now=now)
    if asked is not None:
        asked += [(now, o.fields["seq"]) for o in out if isinstance(o, Ask)]
    return core.mapping.frames_done - before


def _pair(config, stamp_ns: int, seq: int, x: float = 5.0, **cloud_updates):
    cloud, odom = scan_messages(perceive(config, frame(stamp_ns=stamp_ns, points=wall(x=x))), list(config.see.prompts))
    return (seq, odom), (seq, cloud.model_copy(update=cloud_updates))


def _feed(node: MapCore, *items, now: float = 0.0) -> int:
    """Offer messages at one moment; then whatever waits on a gap goes in (its wait is over)."""
    integrated = sum(_offer(node, item, now=now) for item in items)
    return integrated + _drain(node, now=now + node.config.nodes.gap_wait_s + 1)


def test_map_node_counts_and_skips_hostile_scans(config, node):
    assert _feed(node, *_pair(config, 1_000, 0)) == 1
    before = snapshot(node.mapping)
    bad_xyz = _pair(config, 2_000, 1)[1][1].xyz.copy()
    bad_xyz[0] = np.nan
    # Timestamps going backwards, a repeat, NaN points, labels beyond the prompts, other prompts.
    assert _feed(node, *_pair(config, 500, 1), *_pair(config, 1_000, 2)) == 0
    assert _feed(node, *_pair(config, 2_000, 3, xyz=bad_xyz)) == 0
    assert _feed(node, *_pair(config, 3_000, 4, label=np.full(len(bad_xyz), 42, np.int32))) == 0
    assert _feed(node, *_pair(config, 4_000, 5, prompts=["gold"])) == 0
    assert_unchanged(before, node.mapping)
    assert node.stats.errors == {"stale_scan": 2, "PipelineError": 3}
    assert node.last_seq == 5, "refused scans are processed (counted as errors), not a gap to wait for"
    assert _feed(node, *_pair(config, 5_000, 6, x=7.0)) == 1
    assert node.mapping.frames_done == 2 and node.scans_lost == 0


def test_map_node_keeps_one_segmenter_per_map(config, node, tmp_path):
    """The map takes its segmenter from the first scan; a scan labelled by another is refused,
    and the name survives a checkpoint (it is what the bundle says made the labels)."""
    oracle = "oracle (simulator ground truth degraded like CLIPSeg; no learned model)"
    assert _feed(node, *_pair(config, 1_000, 0, segmenter=oracle)) == 1
    assert node.mapping.segmenter == oracle
    before = snapshot(node.mapping)
    assert (
        _feed(node, *_pair(config, 2_000, 1, x=6.0, segmenter="clipseg-onnx (CIDAS/clipseg-rd64-refined, int8)")) == 0
    )
    assert_unchanged(before, node.mapping)
    assert node.stats.errors == {"PipelineError": 1}
    assert _feed(node, *_pair(config, 3_000, 2, x=7.0, segmenter=oracle)) == 1
    node.save()
    assert _core(node.config).mapping.segmenter == oracle


def test_halves_that_never_pair_are_counted(config, node):
    odom, _ = _pair(config, 1_000, 0)
    _, cloud = _pair(config, 2_000, 1)
    assert _feed(node, odom, cloud, now=0.0) == 0
    later_odom, later_cloud = _pair(config, 3_000, 2)
    assert _feed(node, later_odom, later_cloud, now=node.unpaired_s + 1) == 1
    assert node.stats.errors == {"unpaired": 2}


def test_scans_are_integrated_in_perceive_order_across_a_gap(config, node):
    """After a restart, live scans can arrive before the recovered ones: they wait for the gap
    to fill (up to nodes.gap_wait_s), so the map sees every scan, in order."""
    first, second, third, fourth = (_pair(config, 1_000 * (i + 1), i, x=5.0 + i) for i in range(4))
    assert _feed(node, *first) == 1
    assert sum(_offer(node, item, now=1.0) for item in (*fourth, *third)) == 0  # seq 3, then 2: 1 is missing
    assert sum(_offer(node, item, now=2.0) for item in second) == 3  # the gap fills: 1, 2, 3 in order
    assert node.last_seq == 3 and node.scans_lost == 0 and node.stats.errors == {}
    # A gap that never fills: after the wait the node goes on and counts the loss.
    assert sum(_offer(node, item, now=3.0) for item in _pair(config, 9_000, 8, x=9.0)) == 0
    assert _drain(node, now=3.0 + config.nodes.gap_wait_s + 0.1) == 1
    assert node.scans_lost == 4 and node.mapping.frames_done == 5


def test_checkpoint_records_where_the_map_stands(config, node, tmp_path):
    _feed(node, *_pair(config, 1_000, 3))
    node.save()
    again = _core(node.config)
    assert (again.last_seq, again.last_stamp, again.mapping.frames_done) == (3, 1_000, 1)
    assert _feed(again, *_pair(config, 1_000, 3)) == 0 and again.stats.errors == {"stale_scan": 1}


def test_a_gap_asks_perceives_archive_for_the_missing_scans_again_each_second(config, node):
    asked: list[tuple[float, int]] = []
    first, *_, sixth = (_pair(config, 1_000 * (i + 1), i, x=5.0 + i) for i in range(6))
    _feed(node, *first)
    assert sum(_offer(node, item, now=1.0, asked=asked) for item in sixth) == 0  # seq 5 waits: 1-4 are missing
    for clock in (1.5, 2.2):
        assert _drain(node, now=clock, asked=asked) == 0
    # Asked when the gap appeared and again a second later, not in between; only the missing seqs.
    assert asked == [(t, seq) for t in (1.0, 2.2) for seq in (1, 2, 3, 4)]


def test_a_full_inbox_drops_clouds_counted_and_asks_for_them_back(config, tmp_path):
    """At most nodes.map_inbox_scans clouds wait in the inbox; beyond, a cloud is dropped
    undecoded and counted, and its seq (even the last of a replay, with no later scan to show
    the gap) is asked of perceive's archive once the node is free; the answer is integrated."""
    from explorer.channels import Keys

    cfg = config.model_copy(
        update={"nodes": config.nodes.model_copy(update={"state_dir": tmp_path, "map_inbox_scans": 2})}
    )
    node = MapNode(cfg)  # the shell's inbox, no session
    node.core.clock = lambda: 0.0
    asked: list[tuple[float, int]] = []
    key = Keys(cfg.mission_id).cloud(cfg.robot_id)
    pairs = [_pair(cfg, 1_000 * (i + 1), i, x=5.0 + i) for i in range(3)]
    blobs = {
        i: (
            codec.encode(o, mission_id=cfg.mission_id, sender=cfg.robot_id, seq=i, stamp_ns=1),
            codec.encode(c, mission_id=cfg.mission_id, sender=cfg.robot_id, seq=i, stamp_ns=1),
        )
        for i, ((_, o), (_, c)) in enumerate(pairs)
    }
    core = node.core
    for i in range(3):
        node.on_cloud(key, blobs[i][1])
    assert node.inbox.qsize() == 2 and node.stats.errors == {"inbox_full": 1} and core.seen_seq == 2
    for i in range(2):  # the node takes what waited (as its run loop does), with the odometry
        _, message, _ = node.inbox.get_nowait()
        node.inbox_room.release()
        _offer(core, (i, message), now=0.0, asked=asked)
        _offer(core, pairs[i][0], now=0.0, asked=asked)
    assert core.mapping.frames_done == 2 and core.last_seq == 1
    _offer(core, pairs[2][0], now=0.5, asked=asked)  # the dropped scan's odometry came through
    _drain(core, now=1.0, asked=asked)
    assert asked and {seq for _, seq in asked} == {2}  # the tail nobody else would report missing, and only it
    node.on_cloud(key, blobs[2][1])  # the archive's answer
    _, message, _ = node.inbox.get_nowait()
    node.inbox_room.release()
    assert _offer(core, (2, message), now=1.5) == 1 and core.mapping.frames_done == 3 and core.scans_lost == 0


def test_scan_archive_answers_what_it_holds():
    from explorer.nodes.perceive import ScanArchive

    class Query:
        def __init__(self, key):
            self.key_expr, self.replies = key, []

        def reply(self, key, payload):
            self.replies.append((key, payload))

    archive = ScanArchive(size=2)
    for seq in range(3):
        archive.add(seq, b"odom%d" % seq, b"cloud%d" % seq)
    one, gone, every = (
        Query("persephone/m/r/scans/2/*"),
        Query("persephone/m/r/scans/0/*"),
        Query("persephone/m/r/scans/*/*"),
    )
    for query in (one, gone, every):
        archive.answer(query)
    assert one.replies == [("persephone/m/r/scans/2/odom", b"odom2"), ("persephone/m/r/scans/2/cloud", b"cloud2")]
    assert gone.replies == []  # older than the archive: lost, and the map node will count it
    assert [key for key, _ in every.replies] == [
        f"persephone/m/r/scans/{s}/{k}" for s in (1, 2) for k in ("odom", "cloud")
    ]
