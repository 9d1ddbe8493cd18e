"""Dataset adapters yielding `explorer.frames` types: rosbag2/MCAP (`RosbagDataset`), the
simulator's ground truth (`load_ground_truth`), KITTI object layout and PJLab calibration layout."""

from explorer.datasets.ground_truth import GroundTruth, GroundTruthDeposit, load_ground_truth

__all__ = ["GroundTruth", "GroundTruthDeposit", "load_ground_truth"]
