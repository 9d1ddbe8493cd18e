"""bench/bars.py: the bars of bench/scale.py and bench/live.py are constants, and the arithmetic
that grades a run is checked on synthetic per-scan, per-version and per-poll rows (no run)."""

import math

import numpy as np
import pytest

from bench import bars


def _scans(per_minute: dict[int, list[float]]) -> tuple[list[int], list[float]]:
    minutes = [m for m, values in per_minute.items() for _ in values]
    values = [v for vs in per_minute.values() for v in vs]
    return minutes, values


def test_the_issue_bars_are_constants_stated_before_any_run():
    assert bars.SCAN_MEDIAN_LAST_OVER_FIRST == 1.3
    assert bars.SCAN_P95_LAST_OVER_FIRST == 2.0
    assert bars.SCALE_BARS["scan_p95_last_over_first"] == 2.0
    assert bars.SCALE_BARS["version_cpu_last_over_first"] == bars.VERSION_CPU_LAST_OVER_FIRST
    # the live bars are fixed numbers, not a function of the run's keyframe rate
    assert set(bars.LIVE_BARS) >= {"geometry_latency_p95_s", "labelled_latency_p95_s", "min_keyframes_per_s"}
    assert all(isinstance(v, (int, float)) for v in {**bars.SCALE_BARS, **bars.LIVE_BARS}.values())


def test_windows_drop_the_warm_up_minute_only_when_two_full_windows_remain():
    assert bars.windows(range(30)) == ((1, 5), (25, 29), 5)
    assert bars.windows(range(11)) == ((1, 5), (6, 10), 5)
    assert bars.windows(range(10)) == ((0, 4), (5, 9), 5)  # minute 0 kept: 9 minutes are not two windows
    assert bars.windows([0, 1]) == ((0, 0), (1, 1), 1)  # a 2-minute run: first half vs second half
    assert bars.windows([3]) == ((3, 3), (3, 3), 1)
    with pytest.raises(ValueError):
        bars.windows([])


def test_last_over_first_pools_scans_and_does_not_take_a_median_of_medians():
    # first window: minutes 1-5, one slow minute of many scans; a median of per-minute medians
    # (all 1.0 but one) would say 1.0, the pooled median sees the many slow scans.
    per_minute = {0: [50.0] * 10}
    per_minute.update({m: [1.0] * 10 for m in range(1, 5)})
    per_minute[5] = [3.0] * 60  # 60 slow scans in minute 5 against 40 fast ones in minutes 1-4
    per_minute.update({m: [2.0] * 10 for m in range(6, 26)})
    per_minute.update({m: [2.0] * 10 for m in range(26, 31)})
    minutes, values = _scans(per_minute)
    r = bars.last_over_first(minutes, values, 0.5)
    assert r.first_minutes == (1, 5) and r.last_minutes == (26, 30)
    assert r.first == 3.0 and r.last == 2.0 and r.value == pytest.approx(2 / 3)
    assert r.n_first == 100 and r.n_last == 50


def test_p95_ratio_sees_a_tail_the_median_does_not():
    rng = np.random.default_rng(0)
    minutes, values = [], []
    for m in range(31):
        v = rng.normal(5.0, 0.1, 120)
        if m >= 26:
            v[::10] = 40.0  # a registration on one scan in ten: the tail grows, the median does not
        minutes += [m] * len(v)
        values += v.tolist()
    median = bars.last_over_first(minutes, values, 0.5)
    p95 = bars.last_over_first(minutes, values, 0.95)
    assert median.value < bars.SCAN_MEDIAN_LAST_OVER_FIRST
    assert p95.value > bars.SCAN_P95_LAST_OVER_FIRST
    graded = bars.grade(
        {"scan_median_last_over_first": median.value, "scan_p95_last_over_first": p95.value}, bars.SCALE_BARS
    )
    assert graded["scan_median_last_over_first"]["met"] and not graded["scan_p95_last_over_first"]["met"]


def test_last_over_first_leaves_nan_out_and_is_nan_without_a_first_cost():
    r = bars.last_over_first([0, 0, 1, 1], [1.0, math.nan, 2.0, 2.0])
    assert r.value == 2.0 and r.n_first == 1
    assert math.isnan(bars.last_over_first([0, 1], [0.0, 1.0]).value)
    assert math.isnan(bars.last_over_first([], []).value)
    with pytest.raises(ValueError):
        bars.last_over_first([0, 1], [1.0])


def test_amortise_spreads_each_save_over_the_scans_it_covers():
    cost = bars.amortise([1.0] * 7, [(1, 0.4), (4, 0.9)])
    np.testing.assert_allclose(cost, [1.2, 1.2, 1.3, 1.3, 1.3, 1.0, 1.0])
    assert cost.sum() == pytest.approx(7 + 0.4 + 0.9)  # nothing untimed, nothing counted twice
    with pytest.raises(ValueError):
        bars.amortise([1.0] * 3, [(2, 0.1), (1, 0.1)])  # out of order
    with pytest.raises(ValueError):
        bars.amortise([1.0] * 3, [(3, 0.1)])


def test_checkpoint_cost_amortised_moves_the_per_scan_bar():
    # integration flat at 5 ms; the saves grow from 20 ms to 200 ms over the mission (20 scans each)
    minutes = [m for m in range(31) for _ in range(120)]
    integrate = [0.005] * len(minutes)
    saves = [(i, 0.02 if minutes[i] < 15 else 0.2) for i in range(19, len(minutes), 20)]
    bare = bars.last_over_first(minutes, integrate).value
    with_saves = bars.last_over_first(minutes, bars.amortise(integrate, saves)).value
    assert bare == pytest.approx(1.0)
    assert with_saves == pytest.approx((0.005 + 0.01) / (0.005 + 0.001))
    assert with_saves > bars.SCAN_MEDIAN_LAST_OVER_FIRST


def test_window_rate_sums_per_minute_rows():
    rows = [{"minute": m, "checkpoint_bytes": 100 * (m + 1), "scans": 10} for m in range(12)]
    r = bars.window_rate(rows, "checkpoint_bytes", "scans")
    assert r.first_minutes == (1, 5) and r.last_minutes == (7, 11)
    assert r.first == pytest.approx(sum(100 * (m + 1) for m in range(1, 6)) / 50)
    assert r.value == pytest.approx(sum(range(8, 13)) / sum(range(2, 7)))


def test_replay_lag_grows_when_the_map_falls_behind_and_stops_at_the_replay_end():
    s0 = 1_000 * 10**9
    on_time = [(5.0 * k, s0 + int(5e9 * k)) for k in range(10)]
    assert max(bars.replay_lag(on_time)) == pytest.approx(0.0)
    behind = [(5.0 * k, s0 + int(4e9 * k)) for k in range(10)]  # 4 s of mission per 5 s of wall
    lag = bars.replay_lag(behind)
    assert lag[-1] == pytest.approx(9.0) and lag == sorted(lag)
    # after the last scan the wall clock goes on while the nodes finish: not lag
    done = on_time + [(50.0 + 5 * k, on_time[-1][1]) for k in range(1, 4)]
    assert max(bars.replay_lag(done)) == pytest.approx(0.0)
    assert bars.replay_lag([(0.0, -1), (5.0, -1)]) == []
    assert bars.replay_lag([(0.0, -1), (5.0, s0), (10.0, s0 + int(5e9))]) == [0.0, 0.0]


def test_poll_intervals_cost_per_scan_integrated():
    samples = [
        {"t_s": 5, "map": None, "cpu_s": {"map": 1.0}},
        {"t_s": 10, "map": {"frames": 0}, "cpu_s": {"map": 2.0}},
        {"t_s": 15, "map": {"frames": 50}, "cpu_s": {"map": 3.0}},
        {"t_s": 20, "map": {"frames": 50}, "cpu_s": {"map": 3.1}},  # nothing integrated: no interval
        {"t_s": 65, "map": {"frames": 150}, "cpu_s": {"map": 5.1}},
    ]
    minutes, cost = bars.poll_intervals(samples)
    assert minutes == [0, 1]
    assert cost == pytest.approx([20.0, 20.0])


def test_grade_bounds_and_missing_values():
    g = bars.grade(
        {"replay_lag_max_s": 6.0, "min_keyframes_per_s": 0.6, "scan_p95_last_over_first": None, "other": 1.0},
        {**bars.SCALE_BARS, **bars.LIVE_BARS},
    )
    assert not g["replay_lag_max_s"]["met"]
    assert g["min_keyframes_per_s"]["met"]  # a lower bound
    assert g["scan_p95_last_over_first"] == {"value": None, "bar": 2.0, "met": False}
    assert "other" not in g and "replay_dropped" not in g


def test_scale_measured_from_synthetic_runs():
    minutes = [m for m in range(12) for _ in range(10)]
    offline = {
        "scans": {"minute": minutes, "cpu_ms": [5.0 + 0.1 * m for m in minutes]},
        "versions": [{"minute": m, "cpu_s": 0.3 + 0.1 * m, "delta_tiles": 3} for m in range(12)],
        "per_minute": [{"minute": m, "checkpoint_bytes": 500, "scans": 10} for m in range(12)],
        "probes": [
            {"full_encode_cpu_s": 4.0, "no_change_cpu_s": 0.04},
            {"full_encode_cpu_s": 8.0, "no_change_cpu_s": 0.2},
        ],
    }
    s0 = 10**12
    samples = [
        {
            "t_s": 5.0 * k,
            "map": {
                "frames": 50 * k,
                "last_stamp_ns": s0 + int(5e9 * k) - int(0.2e9 * k),
                "map_points": 1000 * k,
                "graph_version": k // 2,
            },
            "cpu_s": {"map": 0.5 * k},
            "rss_mb": {"map": 300 + k},
        }
        for k in range(1, 30)
    ]
    processes = {
        "rate": 1.0,
        "wall_s": 150.0,
        "samples": samples,
        "final": {"map": {"map_points": 29_000, "errors": {"inbox_full": 2}}, "perceive": {"dropped": {"overflow": 1}}},
    }
    m = bars.scale_measured(offline, processes, 140.0)
    assert m["scan_median_last_over_first"]["value"] == pytest.approx(5.9 / 5.3)
    assert m["version_cpu_last_over_first"]["value"] == pytest.approx(1.2 / 0.6)  # minutes 7-11 over 1-5
    assert m["checkpoint_bytes_last_over_first"]["value"] == pytest.approx(1.0)
    assert m["no_change_over_full"]["value"] == pytest.approx(0.025)
    assert m["replay_dropped"]["value"] == 3
    assert m["replay_lag_max_s"]["value"] == pytest.approx(0.2 * 28)
    # from the first poll after a version (2,000 voxels, 302 MiB) to the peak (329 MiB, 29,000 voxels)
    assert m["map_rss_growth_bytes_per_voxel"]["value"] == pytest.approx(27 * 2**20 / 27_000)
    assert m["proc_scan_median_last_over_first"]["value"] == pytest.approx(1.0)
    g = bars.grade({k: v["value"] for k, v in m.items()}, bars.SCALE_BARS)
    assert not g["version_cpu_last_over_first"]["met"] and not g["replay_lag_max_s"]["met"]
    assert not g["replay_dropped"]["met"] and g["scan_median_last_over_first"]["met"]


def test_memory_per_new_voxel_needs_new_ground():
    polls = [(t, 300.0 + t / 10, 1000 * t) for t in range(0, 100, 5)]
    r = bars.memory_per_new_voxel(polls, warmup_s=30)
    assert r["new_voxels"] == 95_000 - 30_000
    assert r["bytes_per_new_voxel"] == pytest.approx(6.5 * 2**20 / 65_000)
    looped = [(t, 300.0 + t / 10, 50_000) for t in range(0, 100, 5)]  # the map stopped growing
    assert math.isnan(bars.memory_per_new_voxel(looped, warmup_s=30)["bytes_per_new_voxel"])


def _live_run(keyframes: int, map_points_growth: int) -> dict:
    polls = []
    for k in range(1, 41):
        latency = {"n": 10 * k, "p50_s": 0.5, "p95_s": 1.0}
        polls.append(
            {
                "t_s": 5.0 * k,
                "load1": 2.0,
                "rss_mib": {"map": 400.0 + k, "perceive": 800.0, "handover": 170.0},
                "cpu_s": {"map": k, "perceive": 2 * k},
                "perceive": {"segmented": keyframes * k // 40, "geometry_only": 50 * k},
                "map": {
                    "frames": 50 * k,
                    "map_points": 100_000 + map_points_growth * k,
                    "latency": latency,
                    "latency_geometry": {"n": 10 * k, "p95_s": 1.5 if k != 20 else 2.5},
                    "latency_labelled": {"n": k, "p95_s": 2.0},
                },
            }
        )
    final = {"perceive": polls[-1]["perceive"], "map": polls[-1]["map"], "handover": None}
    return {"name": "oracle", "seconds": 205.0, "serve_rc": 0, "polls": polls, "final": final}


def test_live_bars_do_not_loosen_when_fewer_keyframes_are_segmented():
    from bench.live import summarise

    many = summarise(_live_run(400, 5_000), 2000, 200.0, 30.0, 60.0, 1.2)
    few = summarise(_live_run(40, 5_000), 2000, 200.0, 30.0, 60.0, 1.2)
    assert many["bars"]["min_keyframes_per_s"]["met"] and not few["bars"]["min_keyframes_per_s"]["met"]
    for s in (many, few):  # the latency budgets are the same constants whatever the keyframe rate
        assert s["bars"]["geometry_latency_p95_s"] == {"value": 2.5, "bar": bars.GEOMETRY_LATENCY_P95_S, "met": False}
        assert s["bars"]["labelled_latency_p95_s"]["met"]
    # 1 MiB per 5 s poll against 5,000 new voxels: ~210 B per new voxel, within 400
    assert many["bars"]["map_rss_bytes_per_new_voxel"]["met"]
    assert 150 < many["bars"]["map_rss_bytes_per_new_voxel"]["value"] < 250


def test_live_memory_per_new_voxel_is_not_taken_on_a_looped_recording():
    from bench.live import summarise

    looped = summarise(_live_run(400, 5_000), 2000, 200.0, 30.0, 60.0, 1.2, looped=True)
    assert looped["bars"]["map_rss_bytes_per_new_voxel"] == {"value": None, "bar": 400, "met": False}
    flat_map = summarise(_live_run(400, 0), 2000, 200.0, 30.0, 60.0, 1.2)  # the map stopped growing
    assert flat_map["bars"]["map_rss_bytes_per_new_voxel"]["value"] is None
