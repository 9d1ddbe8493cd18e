"""Approximate-time pairing: nearest image within slop, each used once, nothing dropped silently."""

from explorer.locate.sync import ApproximateTimeSync

MS = 1_000_000


def _run(images, clouds, slop_ms):
    sync = ApproximateTimeSync(slop_ns=slop_ms * MS)
    events = sorted([(t, "i") for t in images] + [(t, "c") for t in clouds])
    pairs = []
    for t, kind in events:
        pairs += sync.push_image(t * MS, t) if kind == "i" else sync.push_cloud(t * MS, t)
    pairs += sync.flush()
    return pairs, sync.stats


def test_pairs_nearest_image_within_slop():
    images = [0, 66, 133, 200, 266, 333]
    clouds = [5, 105, 205, 305]
    pairs, stats = _run(images, clouds, 40)
    assert pairs == [(0, 5), (133, 105), (200, 205), (333, 305)]
    assert stats.paired == 4 and stats.unmatched_clouds == 0
    assert stats.unmatched_images == 2  # 66 and 266
    assert stats.paired + stats.unmatched_images == len(images)


def test_cloud_without_image_is_counted():
    pairs, stats = _run([0, 1000], [500], 50)
    assert pairs == [] and stats.unmatched_clouds == 1 and stats.unmatched_images == 2


def test_backwards_stamps_are_rejected_and_counted():
    sync = ApproximateTimeSync(slop_ns=10 * MS)
    sync.push_image(100 * MS, "a")
    assert sync.push_image(50 * MS, "b") == []
    assert sync.stats.out_of_order == 1
