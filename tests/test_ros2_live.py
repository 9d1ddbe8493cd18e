"""`inspector listen` publishes its ROS 2 outputs in a real mission (tests/mission.py: handover
router, map, perceive and the Inspector, separate processes over loopback): after the mission a
late subscriber (a Zenoh advanced subscriber with history, as zenoh-bridge-ros2dds declares for
a TRANSIENT_LOCAL reader) connecting to the Inspector's ROS 2 endpoint gets the latest message
of each topic, on the key the bridge maps that topic to, and each decodes (rosbags) to the
values of the Inspector's plan.json and bundle.json; subscribing, as a ROS 2 node would, to
every tile topic the index names, it gets one cloud per tile, and together they are map.pcd."""

from __future__ import annotations

import json
import threading

import numpy as np
import pytest
from mission import INSPECTOR, Mission
from ports import free_port
from sim_helpers import short_recording
from test_ros2_out import TYPES, check_against_folder
from test_ros2_tiles import reassemble

from explorer.transport import connect_retry, open_session
from inspector_stub.ros2_io import read_output_folder
from inspector_stub.ros2_out import DIAGNOSTIC_STATUS, typestore
from schema.messages import HandoverBundle


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    return short_recording(tmp_path_factory.mktemp("sim") / "mine", seed=5)


class RosMission(Mission):
    """The fault tests' mission, its Inspector's ROS 2 outputs listening on `ros2_endpoint`."""

    ros2_endpoint: str = ""

    def process(self, node: str):
        if node == "inspector":
            ros2 = [f"inspector.ros2.listen=[{self.ros2_endpoint}]", "inspector.ros2.connect=[]"]
            return self.spec.inspector(self.out, INSPECTOR, overrides=ros2)
        return super().process(node)


def late_subscriber(endpoint: str, keys: list[str], timeout_s: float = 30.0) -> dict[str, list[bytes]]:
    """Every payload each key delivers to an advanced subscriber with history that joins now."""
    import zenoh.ext as ze

    got: dict[str, list[bytes]] = {k: [] for k in keys}
    complete = threading.Event()
    lock = threading.Lock()

    def on_sample(sample) -> None:
        with lock:
            got[str(sample.key_expr)].append(sample.payload.to_bytes())
            if all(got.values()):
                complete.set()

    with open_session(mode="client", connect=[endpoint], extra_json5=connect_retry()) as session:
        subscribers = [
            ze.declare_advanced_subscriber(
                session, key, on_sample, history=ze.HistoryConfig(detect_late_publishers=True, max_samples=1)
            )
            for key in keys
        ]
        complete.wait(timeout_s)
        complete.clear()
        complete.wait(1.0)  # anything more (there should be nothing: one sample cached per key)
        for subscriber in subscribers:
            subscriber.undeclare()
    return got


def test_listen_publishes_latched_ros2_outputs_a_late_subscriber_gets(recording, tmp_path):
    mission = RosMission(recording, tmp_path, f"tcp/127.0.0.1:{free_port()}")
    mission.ros2_endpoint = f"tcp/127.0.0.1:{free_port()}"
    try:
        mission.start_all()
        end = mission.wait_done()
        version = end["handover"]["bundle_version"]
        assert json.loads((mission.out / "plan.json").read_text())["bundle_version"] == version
        keys = [topic.lstrip("/") for topic in TYPES]
        got = late_subscriber(mission.ros2_endpoint, keys)
        [index_blob] = late_subscriber(mission.ros2_endpoint, ["inspector_1/map_tiles_index"])[
            "inspector_1/map_tiles_index"
        ]
        index = typestore().deserialize_cdr(index_blob, DIAGNOSTIC_STATUS)
        tiles = late_subscriber(mission.ros2_endpoint, [kv.key.lstrip("/") for kv in index.values])
        stats = mission.stats("inspector")
    finally:
        mission.stop_all()
    assert all(len(payloads) == 1 for payloads in got.values()), {k: len(v) for k, v in got.items()}
    assert all(len(payloads) == 1 for payloads in tiles.values()), {k: len(v) for k, v in tiles.items()}
    bundle = HandoverBundle.model_validate_json((mission.out / "bundle.json").read_text())
    assert {kv.value for kv in index.values} == {t.content_hash for t in bundle.tiles}
    print(
        json.dumps(
            {
                "ros2_bytes": {key: len(payloads[0]) for key, payloads in got.items()},
                "late_joiner_tile_bytes": sum(len(p[0]) for p in tiles.values()),
                "tiles": len(tiles),
                "bundle_version": version,
                "map_bytes_out": stats["ros2"]["map_bytes_out"],
                "tiles_published": stats["ros2"]["tiles_published"],
            }
        )
    )
    decoded = {"/" + key: typestore().deserialize_cdr(payloads[0], TYPES["/" + key]) for key, payloads in got.items()}
    check_against_folder(decoded, mission.out)  # the latest: the version the folder holds
    np.testing.assert_array_equal(
        reassemble({k: v[0] for k, v in tiles.items()}, bundle), read_output_folder(mission.out)[2]
    )
    # Three plan messages per completed version; the map only for tiles that changed.
    planned = json.loads((mission.out / "inspector_stats.json").read_text())
    assert planned["planned_versions"][-1] == version
    assert planned["ros2"]["published"] >= 3 * len(planned["planned_versions"]) + len(bundle.tiles)
    assert planned["ros2"]["tiles_published"] >= len(bundle.tiles)
    assert stats["ros2"]["tile_topics"] >= len(bundle.tiles)
    assert set(stats["ros2"]["topics"]) == set(TYPES) | {"/inspector_1/map_tiles_index", "/inspector_1/map_overview"}
    assert set(TYPES) <= set(stats["ros2"]["topics"]) and not [e for e in planned["errors"] if e.startswith("ros2_")]
