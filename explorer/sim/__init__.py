"""World and sensor simulator: procedural or mesh mines with wall deposits, ray-cast camera and
LiDAR, odometry, recorded as rosbag2 (MCAP) with ground truth. Entry point: `simulate`."""

from explorer.sim.config import SimConfig

__all__ = ["SimConfig", "simulate"]


def __getattr__(name: str):
    # Open3D is heavy: load the driver only when it is asked for.
    if name == "simulate":
        from explorer.sim.run import simulate

        return simulate
    raise AttributeError(name)
