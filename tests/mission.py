"""A real mission for the fault tests: the three Explorer nodes (handover router, map,
perceive) and an Inspector, each its own OS process and Zenoh session, started one by one (not
through `explorer serve`, which stops everything when a node dies) so a test can SIGKILL any of
them and start it again on the same state. The processes are explorer/mission.py's, run by
explorer/supervisor.py. Counters come from the nodes' stats queryables."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from explorer.channels import Keys
from explorer.handover.bundle import content_digest
from explorer.mission import Mission as MissionSpec
from explorer.mission import Process
from explorer.node_stats import query_status
from explorer.supervisor import Supervisor
from explorer.transport import connect_retry, open_session
from schema import codec
from schema.messages import HandoverBundle

ROOT = Path(__file__).parents[1]
MISSION = "m-test"
ROBOT = "explorer-1"
INSPECTOR = "inspector-1"
# Deterministic Model (numpy RANSAC) so two missions over the same scans give the same bundle.
OVERRIDES = [
    "model.ransac_backend=numpy",
    "perceive.policy=every_frame",
    "track.checkpoint_every_frames=5",
    "nodes.publish_every_frames=10",
    "nodes.idle_flush_s=1.5",
]


@dataclass
class Mission:
    recording: Path
    root: Path
    endpoint: str
    rate: float = 0.5
    overrides: list[str] = field(default_factory=list)
    wrap: dict[str, list[str]] = field(default_factory=dict)  # node -> command prefix (e.g. ip netns exec NS)
    observer: list[str] | None = None  # prefix to run the stats observer (tests/mission_observer.py) with
    events: list[dict] = field(default_factory=list)  # what the test did, when (logged in the report)

    def __post_init__(self) -> None:
        self.state, self.out = self.root / "state", self.root / "inspector"
        self.keys = Keys(MISSION)
        self.t0 = time.monotonic()
        self.supervisor = Supervisor(stop_timeout_s=20.0)
        self._session = None
        self._observer: subprocess.Popen | None = None
        self._observed: dict[str, dict | None] = {}

    # -- processes ------------------------------------------------------------------------
    @property
    def spec(self) -> MissionSpec:
        """The mission's processes as explorer/mission.py describes them."""
        return MissionSpec(
            MISSION, self.endpoint, self.state, overrides=tuple(OVERRIDES + self.overrides), logs=self.root, cwd=ROOT
        )

    @property
    def procs(self) -> dict[str, subprocess.Popen]:
        return {name: child.proc for name, child in self.supervisor.children.items() if child.proc is not None}

    def process(self, node: str) -> Process:
        if node == "inspector":
            return self.spec.inspector(self.out, INSPECTOR)
        if node == "perceive":
            return self.spec.node(node, recording=self.recording, rate=self.rate)
        return self.spec.node(node)

    def start(self, node: str) -> None:
        """Start `node` (again, after a kill: on the same state, its log appended)."""
        self.start_process(self.process(node).wrapped(*self.wrap.get(node, [])))

    def start_process(self, process: Process) -> subprocess.Popen:
        self.root.mkdir(parents=True, exist_ok=True)
        proc = process.start(self.supervisor)
        self.event("start", process.name)
        return proc

    def kill(self, node: str) -> None:
        proc = self.procs[node]
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        self.event("SIGKILL", node)

    def event(self, what: str, node: str, **extra) -> None:
        self.events.append({"t": round(time.monotonic() - self.t0, 2), "what": what, "node": node, **extra})

    def log(self, node: str) -> str:
        path = self.root / f"{node}.log"
        return path.read_text(errors="replace") if path.exists() else ""

    def start_all(self) -> None:
        """In dependency order: the router first, the Inspector before the map exists."""
        self.start("handover")
        self.start("inspector")
        self.start("map")
        self.start("perceive")

    def stop_all(self) -> None:
        """In reverse start order (perceive, map, the Inspector, the router last): SIGINT,
        SIGKILL after 20 s."""
        self.supervisor.stop_all()
        if self._session is not None:
            self._session.close()
            self._session = None
        if self._observer is not None:
            self._observer.kill()
            self._observer.wait()
            self._observer = None

    # -- observation -------------------------------------------------------------------------
    @property
    def session(self):
        if self._session is None:
            self._session = open_session(
                mode="client",
                connect=[self.endpoint],
                extra_json5=connect_retry(),
            )
        return self._session

    def _observe(self) -> None:
        """Where the test's own session cannot reach the endpoint (another network namespace),
        a small process there polls the stats and prints them, one JSON line per round."""
        import threading

        cmd = [*self.observer, sys.executable, str(Path(__file__).with_name("mission_observer.py")), self.endpoint]
        self._observer = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)

        def read(stream) -> None:
            for line in stream:
                self._observed = json.loads(line)

        threading.Thread(target=read, args=(self._observer.stdout,), daemon=True).start()

    def stats(self, node: str) -> dict | None:
        if self.observer is not None:
            if self._observer is None:
                self._observe()
            return self._observed.get(node)
        return self.query_stats(node)

    def query_stats(self, node: str) -> dict | None:
        """The node's status as its wire JSON (None: no valid answer; the router may be down)."""
        status = query_status(self.session, self.keys, INSPECTOR if node == "inspector" else ROBOT, node)
        return status.as_wire() if status is not None else None

    def wait_for(self, predicate, timeout: float, what: str, poll_s: float = 0.2):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            value = predicate()
            if value:
                return value
            for name, proc in self.procs.items():
                if proc.poll() not in (None, 0):
                    raise AssertionError(
                        f"{name} exited with {proc.returncode} while waiting for {what}:\n{self.log(name)[-3000:]}"
                    )
            time.sleep(poll_s)
        raise AssertionError(
            f"timed out after {timeout:.0f} s waiting for {what}; events {self.events}\n"
            + "\n".join(f"--- {n}\n{self.log(n)[-1500:]}" for n in self.procs)
        )

    def frames(self) -> int:
        mapper = self.stats("map")
        return mapper["frames"] if mapper else -1

    def wait_done(self, timeout: float = 120.0) -> dict:
        """Until perceive has replayed everything, the map node has published its last graph,
        the handover node has cut a bundle from it and the Inspector has acknowledged that."""

        def done():
            explored = self.explorer_done()
            if explored is None:
                return None
            mapper, handover = explored
            if handover["acked"].get(INSPECTOR) != handover["bundle_version"]:
                return None
            return {
                "map": mapper,
                "handover": handover,
                "inspector": self.stats("inspector"),
                "seconds": round(time.monotonic() - self.t0, 1),
            }

        return self.wait_for(done, timeout, "the end of the mission", poll_s=0.5)

    def explorer_done(self) -> tuple[dict, dict] | None:
        """(map stats, handover stats) once the replay is over, the map node has published its
        last graph and the handover node has cut a bundle from it; else None."""
        if self.procs["perceive"].poll() is None:
            return None
        mapper, handover = self.stats("map"), self.stats("handover")
        if not (
            mapper
            and handover
            and mapper["frames"] > 0
            and mapper["published_at_frame"] == mapper["frames"]
            and not mapper["pending"]
        ):
            return None
        if handover["graph_seq"] < mapper["graph_version"] or handover["bundle_version"] == 0:
            return None
        return mapper, handover

    def bundle(self) -> HandoverBundle:
        return codec.decode_as((self.state / "handover" / "latest_bundle.msgpack").read_bytes(), HandoverBundle)

    def inspector_view(self) -> dict:
        """The version the Inspector last planned and the tiles it assembled it from."""
        doc = json.loads((self.out / "bundle.json").read_text())
        return {
            "bundle_version": doc["bundle_version"],
            "tiles": [(t["tile_key"], t["content_hash"]) for t in doc["tiles"]],
        }


def digest(bundle: HandoverBundle) -> str:
    return content_digest(bundle.scene_graph, bundle.polygons, bundle.tiles)


def report_figures(name: str, figures: dict) -> None:
    """Print one test's measured figures as a JSON line; with FAULT_FIGURES=path also append it
    there (docs/reliability.md is written from that file)."""
    line = json.dumps({"test": name, **figures})
    print(line)
    if os.environ.get("FAULT_FIGURES"):
        with open(os.environ["FAULT_FIGURES"], "a") as f:
            f.write(line + "\n")
