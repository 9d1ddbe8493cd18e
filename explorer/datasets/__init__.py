"""Dataset adapters yielding `explorer.frames` types: rosbag2 (MCAP, sqlite3) and ROS 1
(`RosbagDataset`, damaged files read up to the damage by `salvage`), the simulator's ground truth
(`load_ground_truth`), KITTI odometry / raw / object layouts (`kitti`, `kitti_sequence`) and the
PJLab calibration layout. `detect.detect_input` tells the formats apart, `recording.open_recording`
opens any of them."""

from explorer.datasets.ground_truth import GroundTruth, GroundTruthDeposit, load_ground_truth

__all__ = ["GroundTruth", "GroundTruthDeposit", "load_ground_truth"]
