"""Shared helpers of the simulator tests: short recordings and bag reading."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

from explorer.sim.config import SimConfig


def short_config(**overrides) -> SimConfig:
    """A few seconds through a small mine, small camera: seconds, not minutes, per run."""
    base = dict(
        duration_s=2.5,
        total_length_m=40.0,
        n_junctions=1,
        first_junction_m=6.0,
        camera_width=320,
        camera_height=240,
        speed_mps=1.0,
        deposits_per_10m=10.0,
        lidar_columns=1024,
        start_offset_m=2.0,
    )
    base.update(overrides)
    return SimConfig(**base)


def short_recording(out: Path, seed: int, duration_s: float = 3.0) -> Path:
    """Simulate a short_config mission into `out` (bag + ground_truth.json); returns `out`."""
    from explorer.sim.run import simulate

    simulate(short_config(duration_s=duration_s, seed=seed), out, progress=False)
    return out


def raw_messages(bag: Path) -> list[tuple[str, int, bytes]]:
    with AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as reader:
        return [(c.topic, t, bytes(raw)) for c, t, raw in reader.messages()]


def topic_messages(bag: Path, topic: str) -> list:
    with AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as reader:
        conns = [c for c in reader.connections if c.topic == topic]
        return [reader.deserialize(raw, c.msgtype) for c, _, raw in reader.messages(connections=conns)]


def nearest_pixel_labels(labels: np.ndarray, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Label (N,) at the pixel nearest each uv (N, 2) and a mask of uv inside the image."""
    h, w = labels.shape
    finite = np.isfinite(uv).all(axis=1) & (np.abs(uv) < 1e6).all(axis=1)
    safe = np.where(finite[:, None], uv, -10.0)
    iu = np.round(safe[:, 0]).astype(np.int64)
    iv = np.round(safe[:, 1]).astype(np.int64)
    inside = finite & (iu >= 0) & (iu < w) & (iv >= 0) & (iv < h)
    out = np.full(uv.shape[0], -1, dtype=np.int64)
    out[inside] = labels[iv[inside], iu[inside]]
    return out, inside
