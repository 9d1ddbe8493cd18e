"""Which recording a path names: the input formats every `--input` takes, told apart by the
files they hold (nothing is opened or decoded here, so a wrong folder is refused at once).

| kind | what is looked for |
|---|---|
| `simulator` | `bag/` (a rosbag2 folder) and `ground_truth.json` beside it |
| `rosbag2` | `metadata.yaml` with `.mcap` or `.db3` storage files |
| `ros1` | a `.bag` file, or a folder holding exactly one |
| `kitti_odometry` | `velodyne/*.bin`, `image_2/*.png`, `calib.txt` (optional `times.txt`, `poses/NN.txt` two levels up or `poses.txt`) |
| `kitti_raw` | `velodyne_points/data/*.bin`, `image_02/data/*.png`, `calib_cam_to_cam.txt` and
  `calib_velo_to_cam.txt` beside it or one level up (optional `oxts/data/*.txt`) |
| `kitti_object` | `velodyne/*.bin`, `image_2/*.png`, `calib/*.txt` (one calibration per frame) |
| `pjlab` | `*-intrinsic.json`, `*-extrinsic.json`, a `.pcd` and a `.png`/`.jpg` (PJLab SensorsCalibration) |
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

# What the one-line refusal of an unknown folder lists: each format and what marks it.
FORMATS: tuple[tuple[str, str], ...] = (
    ("simulator output", "bag/ + ground_truth.json"),
    ("rosbag2", "metadata.yaml + .mcap or .db3"),
    ("ROS 1", "a .bag file"),
    ("KITTI odometry sequence", "velodyne/ + image_2/ + calib.txt"),
    ("KITTI raw drive", "velodyne_points/data/ + image_02/data/ + calib_cam_to_cam.txt, calib_velo_to_cam.txt"),
    ("KITTI object frames", "velodyne/ + image_2/ + calib/"),
    ("PJLab calibration", "*-intrinsic.json + *-extrinsic.json + .pcd + .png"),
)

KIND_NAMES = {
    "rosbag2": "rosbag2",
    "ros1": "ROS 1 bag",
    "kitti_odometry": "KITTI odometry sequence",
    "kitti_raw": "KITTI raw drive",
    "kitti_object": "KITTI object frames",
    "pjlab": "PJLab calibration layout",
}


class UnknownInput(ValueError):
    """A path that is none of the known input formats."""

    hint = "docs/own-data.md shows each format's layout"


@dataclass(frozen=True)
class DetectedInput:
    """kind: one of KIND_NAMES; path: what the adapter opens (a bag folder or file, a dataset
    folder); truth: the simulator's ground_truth.json when there is one (the oracle needs it)."""

    kind: str
    path: Path
    truth: Path | None = None
    simulator: bool = False

    @property
    def name(self) -> str:
        name = KIND_NAMES[self.kind]
        if self.kind == "rosbag2":
            storage = [s for s, pattern in (("MCAP", "*.mcap"), ("sqlite3", "*.db3")) if _any(self.path, pattern)]
            name += f" ({', '.join(storage) or 'no storage file'})"
        return ("simulator output, " if self.simulator else "") + name


def _any(folder: Path, pattern: str) -> bool:
    return next(iter(folder.glob(pattern)), None) is not None


def kitti_raw_calib_dir(drive: Path) -> Path | None:
    """The folder holding a KITTI raw drive's calib_*.txt: the drive itself or its date folder."""
    for folder in (drive, drive.parent):
        if (folder / "calib_cam_to_cam.txt").is_file() and (folder / "calib_velo_to_cam.txt").is_file():
            return folder
    return None


def _truth_beside(path: Path) -> Path | None:
    for candidate in (path / "ground_truth.json", path.parent / "ground_truth.json"):
        if candidate.is_file():
            return candidate
    return None


def detect_input(path: Path | str, look_inside: bool = True) -> DetectedInput:
    """The format of the recording at `path`; UnknownInput (one line: the formats, what was
    looked for, and a recording one level down when there is one) when it is none of them."""
    path = Path(path)
    if not path.exists():
        raise UnknownInput(f"{path} does not exist")
    if path.is_file():
        if path.suffix == ".bag":
            return DetectedInput("ros1", path, _truth_beside(path.parent))
        if path.name == "metadata.yaml":
            return detect_input(path.parent)
        raise UnknownInput(_unknown(path, f"a file ({path.suffix or 'no suffix'})"))
    if (path / "bag").is_dir():
        inner = detect_input(path / "bag")
        truth = path / "ground_truth.json"
        return DetectedInput(inner.kind, inner.path, truth if truth.is_file() else None, simulator=True)
    if (path / "metadata.yaml").is_file():
        truth = path.parent / "ground_truth.json"
        return DetectedInput("rosbag2", path, truth if truth.is_file() else None)
    bags = sorted(path.glob("*.bag"))
    if len(bags) == 1:
        return DetectedInput("ros1", bags[0], _truth_beside(path))
    if (path / "velodyne").is_dir() and (path / "image_2").is_dir():
        if (path / "calib").is_dir():
            return DetectedInput("kitti_object", path)
        if (path / "calib.txt").is_file():
            return DetectedInput("kitti_odometry", path)
    if (path / "velodyne_points" / "data").is_dir() and kitti_raw_calib_dir(path) is not None:
        return DetectedInput("kitti_raw", path)
    if _any(path, "*-intrinsic.json") and _any(path, "*-extrinsic.json"):
        return DetectedInput("pjlab", path)
    found = sorted(p.name + ("/" if p.is_dir() else "") for p in path.iterdir())
    shown = ", ".join(found[:8]) + (f" and {len(found) - 8} more" if len(found) > 8 else "")
    if len(bags) > 1:
        shown = f"{len(bags)} .bag files (give one): " + shown
    elif _any(path, "*.mcap") or _any(path, "*.db3"):
        shown = "a .mcap/.db3 without metadata.yaml (give the rosbag2 folder `ros2 bag record` wrote): " + shown
    inner = _recording_inside(path) if look_inside else None
    if inner is not None:
        shown = f"{shown}; {inner.path.relative_to(path)} inside is a {inner.name}: give that"
    raise UnknownInput(_unknown(path, shown or "an empty folder"))


def _recording_inside(path: Path) -> DetectedInput | None:
    """The first recording one level down (`sequences/` holding `00/`, a date folder holding its
    drives), to name in the refusal."""
    for child in sorted(p for p in path.iterdir() if p.is_dir())[:50]:
        try:
            return detect_input(child, look_inside=False)
        except UnknownInput:
            continue
    return None


def _unknown(path: Path, found: str) -> str:
    looked = "; ".join(f"{name} ({marks})" for name, marks in FORMATS)
    return f"{path} is no recording this reads: found {found}; looked for {looked}"
