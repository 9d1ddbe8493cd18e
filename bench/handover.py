"""Handover benchmark, map codec part: our codec vs Draco (DracoPy) vs zstd of raw float32.

Clouds: (a) a synthetic rough mine tunnel (4 m wide, 50 m long, ~1.5 cm sampling, a few million
points), (b) the real KITTI velodyne scans and (c) the PJLab lidar scan, the last two read from
``../shared/data/real`` and skipped when it is absent. For each maximum error (1 mm, 5 mm, 1 cm):

- ours: ``explorer.handover.map_codec`` at that bound;
- Draco, two ways, both at a measured max error <= ours:
  * ``grid``: Draco's quantisation grid set to our voxel step (quantization_range = step *
    (2**bits - 1)), i.e. the same error by construction;
  * ``bits``: Draco's default range (the cloud's extent) at the fewest quantization_bits whose
    measured error is <= ours;
  the smaller of the two is the one we compare against;
  * ``grid-voxels``: Draco on the same grid fed our deduplicated voxel centres, which compares
    the entropy coders alone (reported, not used for the ratio: it borrows our voxelisation);
- zstd level 19 of the raw float32 xyz (lossless).

Errors are measured, not assumed: the L-inf distance from every decoded point to its nearest input
point and from every input point to its nearest decoded point (scipy cKDTree), max of both, because
both codecs reorder points and ours deduplicates voxels. Throughput is input points per second.

Run: ``PYTHONPATH=. python bench/handover.py [--quick] [--json out.json]``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))  # run as a script: bench.results

from bench import results  # noqa: E402
from explorer.handover import map_codec, tiles  # noqa: E402

SHARED_REAL = REPO.parent / "shared" / "data" / "real"
ERRORS_M = (0.001, 0.005, 0.01)


# --- clouds -------------------------------------------------------------------------------------


def _smooth_noise(
    rng: np.random.Generator,
    s: np.ndarray,
    t: np.ndarray,
    wavelength: float,
    amplitude: float,
    period_t: float,
) -> np.ndarray:
    """Band-limited 2-D roughness: a sum of random plane waves at one wavelength (metres)."""
    out = np.zeros_like(s)
    for _ in range(6):
        ang = rng.uniform(0, np.pi)
        k = 2 * np.pi / wavelength
        # The circumferential frequency is rounded so the field is continuous around the tunnel.
        kt = np.round(k * np.sin(ang) * period_t / (2 * np.pi)) * 2 * np.pi / period_t
        out += np.cos(k * np.cos(ang) * s + kt * t + rng.uniform(0, 2 * np.pi))
    return out * amplitude / np.sqrt(3.0)


def synthetic_tunnel(length_m: float = 50.0, spacing_m: float = 0.015, seed: int = 0) -> np.ndarray:
    """A mine drift surface: horseshoe section 4 m wide (arched roof, flat floor), rough walls.

    Roughness at 5 m, 1 m, 25 cm, 6 cm and 1.5 cm wavelengths (the overbreak, blast-hole and
    grain scales of a drilled-and-blasted drift) plus 2 mm sensor noise; samples on a jittered grid
    of ``spacing_m`` over the surface. Returns (N,3) float32 metres, x across, y along, z up.
    """
    rng = np.random.default_rng(seed)
    half_w, wall_h = 2.0, 1.5
    arch_len = np.pi * half_w
    perimeter = 2 * wall_h + arch_len  # walls + arch; the floor is added separately
    n_s = int(length_m / spacing_m)
    n_t = int(perimeter / spacing_m)
    s = (np.arange(n_s)[:, None] + rng.uniform(-0.3, 0.3, (n_s, n_t))) * spacing_m
    t = (np.arange(n_t)[None, :] + rng.uniform(-0.3, 0.3, (n_s, n_t))) * spacing_m
    s, t = s.ravel(), t.ravel()
    # Arc-length parameter t: up the left wall, over the arch, down the right wall.
    x = np.empty_like(t)
    z = np.empty_like(t)
    nx = np.empty_like(t)
    nz = np.empty_like(t)
    left = t < wall_h
    arch = (t >= wall_h) & (t < wall_h + arch_len)
    right = t >= wall_h + arch_len
    x[left], z[left], nx[left], nz[left] = -half_w, t[left], -1.0, 0.0
    phi = np.pi - (t[arch] - wall_h) / half_w
    x[arch], z[arch] = half_w * np.cos(phi), wall_h + half_w * np.sin(phi)
    nx[arch], nz[arch] = np.cos(phi), np.sin(phi)
    x[right], z[right], nx[right], nz[right] = half_w, perimeter - t[right], 1.0, 0.0
    rough = sum(
        _smooth_noise(rng, s, t, wl, amp, perimeter)
        for wl, amp in [(5.0, 0.12), (1.0, 0.05), (0.25, 0.015), (0.06, 0.004), (0.015, 0.001)]
    )
    rough += rng.normal(0, 0.002, s.shape)
    wall = np.stack([x + nx * rough, s, z + nz * rough], axis=1)
    # Floor: flat with ruts and small rubble roughness.
    n_x = int(2 * half_w / spacing_m)
    fs = (np.arange(n_s)[:, None] + rng.uniform(-0.3, 0.3, (n_s, n_x))) * spacing_m
    fx = (np.arange(n_x)[None, :] + rng.uniform(-0.3, 0.3, (n_s, n_x))) * spacing_m - half_w
    fs, fx = fs.ravel(), fx.ravel()
    fz = (
        -0.03 * np.exp(-(((np.abs(fx) - 1.0) / 0.2) ** 2))
        + _smooth_noise(rng, fs, fx, 0.3, 0.01, 1e9)
        + rng.normal(0, 0.002, fs.shape)
    )
    floor = np.stack([fx, fs, fz], axis=1)
    return np.concatenate([wall, floor]).astype(np.float32)


def load_kitti() -> list[tuple[str, np.ndarray]]:
    folder = SHARED_REAL / "kitti" / "training" / "velodyne"
    out = []
    for f in sorted(folder.glob("*.bin")) if folder.is_dir() else []:
        xyzr = np.fromfile(f, dtype=np.float32).reshape(-1, 4)
        out.append((f"kitti/{f.stem}", np.ascontiguousarray(xyzr[:, :3])))
    return out


def load_pjlab() -> list[tuple[str, np.ndarray]]:
    path = SHARED_REAL / "pjlab_lidar2camera" / "auto_calib" / "calib.pcd"
    if not path.is_file():
        return []
    import open3d as o3d

    pts = np.asarray(o3d.io.read_point_cloud(str(path)).points, dtype=np.float32)
    return [("pjlab/calib", pts[np.all(np.isfinite(pts), axis=1)])]


# --- measurement --------------------------------------------------------------------------------


def two_way_linf(ref: np.ndarray, ref_tree: cKDTree, out: np.ndarray) -> float:
    """max(L-inf from each decoded point to the input, from each input point to the decoded)."""
    out64 = out.astype(np.float64)
    a = ref_tree.query(out64, p=np.inf)[0].max()
    b = cKDTree(out64).query(ref, p=np.inf)[0].max()
    return float(max(a, b))


@dataclass
class Row:
    cloud: str
    n_points: int
    max_error_m: float
    codec: str
    bytes: int
    measured_error_m: float
    enc_mpts_s: float
    dec_mpts_s: float
    note: str = ""


def _timed(fn, *args, **kw):
    t = time.perf_counter()
    out = fn(*args, **kw)
    return out, time.perf_counter() - t


def bench_ours(name, pts, ref, tree, e) -> Row:
    blob, t_enc = _timed(map_codec.encode, pts, e)
    dec, t_dec = _timed(map_codec.decode_points, blob)
    err = two_way_linf(ref, tree, dec)
    n = len(pts)
    return Row(name, n, e, "ours", len(blob), err, n / t_enc / 1e6, n / t_dec / 1e6, f"{len(dec)} voxels")


def _draco_once(pts, bits, qrange=None, origin=None):
    import DracoPy

    kw = {"quantization_bits": int(bits), "compression_level": 10}
    if qrange is not None:
        kw["quantization_range"] = float(qrange)
        kw["quantization_origin"] = [float(v) for v in origin]
    blob, t_enc = _timed(DracoPy.encode, pts, **kw)
    dec, t_dec = _timed(DracoPy.decode, blob)
    return blob, np.asarray(dec.points, dtype=np.float32), t_enc, t_dec


def bench_draco(name, pts, ref, tree, e, our_err, voxels=None) -> list[Row]:
    """Draco at the same grid step as ours, and at its fewest passing quantization bits."""
    n = len(pts)
    rows = []
    lo = pts.min(axis=0).astype(np.float64)
    extent = float((pts.max(axis=0) - lo).max())
    step = map_codec.grid_step(e, float(np.abs(pts).max()))
    bits = int(np.ceil(np.log2(extent / step + 1)))
    if bits <= 30:
        qrange = step * (2**bits - 1)
        blob, dec, te, td = _draco_once(pts, bits, qrange, lo)
        err = two_way_linf(ref, tree, dec)
        note = f"bits={bits}, step={step * 1e3:.3f} mm"
        if err > our_err:
            note += "; error above ours, not compared"
        rows.append(Row(name, n, e, "draco-grid", len(blob), err, n / te / 1e6, n / td / 1e6, note))
    # Draco fed our deduplicated voxel centres on the same grid: isolates the entropy coders
    # (Draco otherwise also pays for the duplicate samples our voxelisation drops).
    if bits <= 30 and voxels is not None:
        blob, dec, te, td = _draco_once(voxels, bits, qrange, lo)
        err = two_way_linf(ref, tree, dec)
        rows.append(
            Row(
                name,
                n,
                e,
                "draco-grid-voxels",
                len(blob),
                err,
                n / te / 1e6,
                n / td / 1e6,
                "Draco on our voxel centres; coder-only comparison",
            )
        )
    # Draco's own range: error halves per extra bit; start from the bits the extent implies.
    guess = max(1, int(np.floor(np.log2(extent / (2 * our_err) + 1))))
    for b in range(guess, 31):
        blob, dec, te, td = _draco_once(pts, b)
        err = two_way_linf(ref, tree, dec)
        if err <= our_err:
            rows.append(
                Row(
                    name,
                    n,
                    e,
                    "draco-bits",
                    len(blob),
                    err,
                    n / te / 1e6,
                    n / td / 1e6,
                    f"bits={b}",
                )
            )
            break
    return rows


def bench_zstd(name, pts) -> Row:
    import zstandard

    raw = np.ascontiguousarray(pts, dtype=np.float32).tobytes()
    blob, te = _timed(zstandard.ZstdCompressor(level=19).compress, raw)
    _, td = _timed(zstandard.ZstdDecompressor().decompress, blob)
    n = len(pts)
    return Row(name, n, 0.0, "zstd19-raw", len(blob), 0.0, n / te / 1e6, n / td / 1e6, "lossless")


def bench_tiling(name, pts, e, tile_size) -> Row:
    blobs, t_enc = _timed(tiles.encode_tiles, pts, tile_size, e)
    _, t_dec = _timed(tiles.decode_tiles, blobs, tile_size)
    n = len(pts)
    return Row(
        name,
        n,
        e,
        f"ours-tiled-{tile_size:g}m",
        sum(map(len, blobs.values())),
        float("nan"),
        n / t_enc / 1e6,
        n / t_dec / 1e6,
        f"{len(blobs)} tiles",
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="10 m tunnel instead of 50 m")
    ap.add_argument("--json", type=Path, help="write all rows here")
    ap.add_argument("--tile-size", type=float, default=10.0)
    results.add_arguments(ap)
    args = ap.parse_args()
    run = results.start("handover", variant="quick" if args.quick else None)

    clouds = [("tunnel-sim", synthetic_tunnel(10.0 if args.quick else 50.0))]
    real = load_kitti() + load_pjlab()
    if not real:
        print(f"# real data skipped: {SHARED_REAL} not found")
    clouds += real

    rows: list[Row] = []
    print(
        f"{'cloud':<14}{'points':>9}{'e (mm)':>8}  {'codec':<18}{'bytes':>10}{'bits/pt':>8}"
        f"{'err (mm)':>10}{'enc Mpt/s':>10}{'dec Mpt/s':>10}  note"
    )

    def show(r: Row) -> None:
        rows.append(r)
        print(
            f"{r.cloud:<14}{r.n_points:>9}{r.max_error_m * 1e3:>8.1f}  {r.codec:<18}{r.bytes:>10}"
            f"{8 * r.bytes / r.n_points:>8.2f}{r.measured_error_m * 1e3:>10.4f}"
            f"{r.enc_mpts_s:>10.2f}{r.dec_mpts_s:>10.2f}  {r.note}",
            flush=True,
        )

    summary = []
    for name, pts in clouds:
        ref = pts.astype(np.float64)
        tree = cKDTree(ref)
        show(bench_zstd(name, pts))
        for e in ERRORS_M:
            ours = bench_ours(name, pts, ref, tree, e)
            show(ours)
            assert ours.measured_error_m <= e, "codec broke its error bound"
            voxels = map_codec.decode_points(map_codec.encode(pts, e))
            dracos = bench_draco(name, pts, ref, tree, e, ours.measured_error_m, voxels)
            for r in dracos:
                show(r)
            if name == "tunnel-sim":
                show(bench_tiling(name, pts, e, args.tile_size))
            fair = [r for r in dracos if r.measured_error_m <= ours.measured_error_m and r.codec != "draco-grid-voxels"]
            best = min(fair, key=lambda r: r.bytes)
            summary.append(
                (
                    name,
                    e,
                    best.bytes / ours.bytes,
                    best.codec,
                    ours.enc_mpts_s / best.enc_mpts_s,
                    ours.dec_mpts_s / best.dec_mpts_s,
                )
            )
    print("\n# ratios: Draco bytes / our bytes at Draco measured error <= ours (higher is better)")
    for name, e, ratio, codec, enc_speed, dec_speed in summary:
        print(
            f"{name:<14} e={e * 1e3:>4.1f} mm  draco/ours = {ratio:5.2f}x  (vs {codec}; "
            f"speed ours/Draco: encode {enc_speed:.2f}x, decode {dec_speed:.2f}x)"
        )
    zs = {r.cloud: r.bytes for r in rows if r.codec == "zstd19-raw"}
    print("\n# ratios: zstd(raw float32) bytes / our bytes")
    for r in rows:
        if r.codec == "ours":
            print(f"{r.cloud:<14} e={r.max_error_m * 1e3:>4.1f} mm  zstd/ours = {zs[r.cloud] / r.bytes:6.2f}x")
    if args.json:
        args.json.write_text(json.dumps([asdict(r) for r in rows], indent=1))
    ratios = [
        {
            "cloud": n,
            "max_error_m": e,
            "draco_over_ours_bytes": ratio,
            "draco": c,
            "encode_speed": es,
            "decode_speed": ds,
        }
        for n, e, ratio, c, es, ds in summary
    ]
    saved = run.save(
        {"real_data": bool(real), "rows": [asdict(r) for r in rows], "ratios": ratios}, directory=args.results
    )
    print(f"saved {saved}")


if __name__ == "__main__":
    main()
