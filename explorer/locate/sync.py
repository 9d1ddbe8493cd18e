"""Approximate-time pairing of camera images with LiDAR scans on unsynchronised clocks.

Each scan is paired with the nearest-in-time image within `slop`, each image used at most
once. A pairing is only decided when no later message could change it (an image later than
`t_scan + slop` has arrived), so the streaming result equals the offline one. Messages that
can no longer be paired are counted, never silently dropped (with `emit_unpaired`, a scan no
image pairs with comes out as (None, scan), in its place in time, for the geometry map);
messages whose stamp goes backwards on their own stream are rejected and counted.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from typing import Generic, TypeVar

ImageT = TypeVar("ImageT")
CloudT = TypeVar("CloudT")


@dataclass
class SyncStats:
    paired: int = 0
    unmatched_images: int = 0
    unmatched_clouds: int = 0
    out_of_order: int = 0


@dataclass
class ApproximateTimeSync(Generic[ImageT, CloudT]):
    """Streaming pairer. `push_image` / `push_cloud` return the pairs they complete as
    (image, cloud) tuples; `flush` resolves what is left at the end of a stream."""

    slop_ns: int
    stats: SyncStats = field(default_factory=SyncStats)
    emit_unpaired: bool = False
    _images: deque = field(default_factory=deque)  # (stamp_ns, image), increasing
    _clouds: deque = field(default_factory=deque)  # (stamp_ns, cloud), increasing
    _last_image_ns: int | None = None
    _last_cloud_ns: int | None = None

    def push_image(self, stamp_ns: int, image: ImageT) -> list[tuple[ImageT, CloudT]]:
        if self._last_image_ns is not None and stamp_ns <= self._last_image_ns:
            self.stats.out_of_order += 1
            return []
        self._last_image_ns = stamp_ns
        self._images.append((stamp_ns, image))
        return self._resolve(final=False)

    def push_cloud(self, stamp_ns: int, cloud: CloudT) -> list[tuple[ImageT, CloudT]]:
        if self._last_cloud_ns is not None and stamp_ns <= self._last_cloud_ns:
            self.stats.out_of_order += 1
            return []
        self._last_cloud_ns = stamp_ns
        self._clouds.append((stamp_ns, cloud))
        return self._resolve(final=False)

    def flush(self) -> list[tuple[ImageT, CloudT]]:
        pairs = self._resolve(final=True)
        self.stats.unmatched_images += len(self._images)
        self._images.clear()
        return pairs

    def _resolve(self, final: bool) -> list[tuple[ImageT, CloudT]]:
        pairs: list[tuple[ImageT, CloudT]] = []
        while self._clouds:
            t_cloud, cloud = self._clouds[0]
            # Images too old for this (and so every later) scan can never pair.
            while self._images and self._images[0][0] < t_cloud - self.slop_ns:
                self._images.popleft()
                self.stats.unmatched_images += 1
            decided = final or (self._last_image_ns is not None and self._last_image_ns > t_cloud + self.slop_ns)
            if not decided:
                break
            self._clouds.popleft()
            best = None
            for index, (t_image, _) in enumerate(self._images):
                if t_image > t_cloud + self.slop_ns:
                    break
                if best is None or abs(t_image - t_cloud) < abs(self._images[best][0] - t_cloud):
                    best = index
            if best is None:
                self.stats.unmatched_clouds += 1
                if self.emit_unpaired:
                    pairs.append((None, cloud))
                continue
            # Earlier images are passed over for good: pairs never cross in time.
            for _ in range(best):
                self._images.popleft()
                self.stats.unmatched_images += 1
            _, image = self._images.popleft()
            pairs.append((image, cloud))
            self.stats.paired += 1
        return pairs
