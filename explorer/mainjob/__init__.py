"""The main job (`make run` -> `explorer demo`): one whole mission on one machine, run as it runs
on two robots, then scored and drawn.

1. simulate the embedded default mine (procedural, seed 0, 40 s), cached in `runs/cache/` under
   a digest of the simulator config;
2. start `inspector listen` and `explorer serve` (which starts the handover, map and perceive
   nodes) as separate OS processes, each with its own Zenoh session on loopback, as on two
   machines; the recording is replayed, the Inspector fetches and verifies the bundle, plans its
   stand-off poses and acknowledges; `serve --exit-when-acked` then stops the Explorer side and
   the Inspector is stopped with SIGINT. A third, read-only session of this process polls the
   nodes' stats queryables for the progress bar and the link timeline. With `secure`, the link
   is mutual TLS with access control and signed bundles, identities made for the run;
3. scores the bundle *the Inspector received* against the simulator's ground truth
   (`explorer.evaluate`), and writes summary.txt, metrics.json, PNG plots, an HTML report and
   a Rerun recording into `runs/<timestamp>/`.

The segmenter is the configured one: the *oracle* (simulator masks degraded like CLIPSeg)
unless `see.segmenter=clipseg` and `see.model_dir` name a bundle (docs/models.md).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from explorer.config import MissionConfig, dump_config
from explorer.mainjob.cache import (
    default_sim_config,
    ensure_recording,
    recording_key,
    simulator_digest,
)
from explorer.mainjob.common import INSPECTOR_ID, ROOT, MainJobError
from explorer.mainjob.mission import _bag_scans, free_port, run_mission, secure_config
from explorer.mainjob.summary import (
    FIG5_CAPTIONS,
    fig5_from_mapping,
    format_summary,
    keyframes,
    map_confidence,
    restore_mapping,
    segmenter_description,
    summarise,
)
from explorer.sim.config import SimConfig

__all__ = [
    "INSPECTOR_ID",
    "ROOT",
    "MainJobError",
    "MainJobResult",
    "default_sim_config",
    "ensure_recording",
    "fig5_from_mapping",
    "format_summary",
    "free_port",
    "keyframes",
    "map_confidence",
    "recording_key",
    "restore_mapping",
    "run_main_job",
    "run_mission",
    "secure_config",
    "segmenter_description",
    "simulator_digest",
    "summarise",
    "_bag_scans",
]


@dataclass
class MainJobResult:
    out: Path
    summary: dict[str, Any]
    table: str
    seconds: dict[str, float] = field(default_factory=dict)


def run_main_job(
    config: MissionConfig,
    sim: SimConfig | None = None,
    out_root: Path = Path("runs"),
    cache_dir: Path = Path("runs/cache"),
    out: Path | None = None,
    rate: float = 0.0,
    timeout_s: float = 480.0,
    n_keyframes: int = 4,
    gate_m: float = 1.0,
    progress: bool = True,
    secure: bool = False,
) -> MainJobResult:
    """The whole main job; see the module docstring. Everything lands in `out` (default
    out_root/<UTC timestamp>). secure: the link with mutual TLS, access control and signed
    bundles, identities made for this run in `out/tls` (secure_config)."""
    from explorer.html_report import write_html_report
    from explorer.plots import plot_fig5, plot_top_view
    from explorer.report import truth_deposits
    from explorer.rerun_log import keyframe_strip, write_rrd

    if config.nodes.tls_root_ca is not None or config.nodes.access_control or config.nodes.signing_key is not None:
        raise MainJobError(
            "the main job makes its own TLS identities and signing key: pass --secure instead of the "
            "nodes.tls_*/access_control/signing_key settings (or run serve and listen by hand, docs/security.md)"
        )
    sim = sim or default_sim_config()
    out = Path(out) if out is not None else Path(out_root) / time.strftime("%Y%m%d-%H%M%S", time.gmtime())
    out.mkdir(parents=True, exist_ok=True)
    seconds: dict[str, float] = {}
    t = time.monotonic()
    recording, cached = ensure_recording(sim, cache_dir, progress)
    seconds["simulate" if not cached else "simulate (cached)"] = time.monotonic() - t
    print(f"recording: {recording} ({'cached' if cached else 'simulated now'})", flush=True)
    print(f"segmenter: {segmenter_description(config)}", flush=True)
    config_file = out / "config.yaml"
    # A fresh loopback port per run, so a second job (or a test) beside this one cannot cross it.
    nodes = config.nodes.model_copy(
        update={
            "state_dir": out.resolve() / "explorer_state",
            "endpoint": f"{'tls' if secure else 'tcp'}/127.0.0.1:{free_port()}",
        }
    )
    config = config.model_copy(update={"nodes": nodes})
    if secure:
        config = secure_config(config, out / "tls")
        print(f"link: mutual TLS, access control, signed bundles (identities in {out / 'tls'})", flush=True)
    else:
        print(
            "link: plain TCP on loopback, a lab run: no TLS, no access control, unsigned bundles (--secure)", flush=True
        )
    dump_config(config, config_file)

    t = time.monotonic()
    mission = run_mission(recording, out, config, config_file, rate=rate, timeout_s=timeout_s, progress=progress)
    seconds["mission"] = time.monotonic() - t

    t = time.monotonic()
    summary, bundle, plan, mapping = summarise(out, recording, config, mission, gate_m)
    (out / "metrics.json").write_text(json.dumps(summary["evaluation"], indent=1, default=float))
    report = out / "report"
    fig5 = fig5_from_mapping(mapping, bundle, config.see.tau)
    images = [(p.name, c) for p, c in zip(plot_fig5(fig5, report), FIG5_CAPTIONS, strict=True)]
    truth = truth_deposits(recording / "ground_truth.json")
    map_xyz = mapping.world_map.points()
    plot_top_view(map_xyz, bundle, plan, truth, report / "top_view.png")
    images.insert(
        0,
        (
            "top_view.png",
            "Top view of the mine: the map from above, the received polygons by mineral (ground truth dashed), "
            "areas with their priority rank, the Inspector's stand-off poses in visit order.",
        ),
    )
    seconds["evaluate + plots"] = time.monotonic() - t

    t = time.monotonic()
    frames = keyframes(recording, config, n_keyframes)
    conf = map_confidence(map_xyz, mapping, radius_m=2 * config.nodes.map_voxel_m)
    rrd = write_rrd(out / "mission.rrd", map_xyz, conf, bundle, plan, frames, list(config.see.prompts))
    if keyframe_strip(frames, list(config.see.prompts), report / "keyframes.png") is not None:
        images.insert(
            1,
            (
                "keyframes.png",
                "Camera keyframes and the segmenter's confidence per prompt as heat maps "
                f"({summary['segmenter'].split(':')[0]} segmenter; the same frames are in mission.rrd).",
            ),
        )
    seconds["rerun"] = time.monotonic() - t

    summary["seconds"].update({f"step {k}": v for k, v in seconds.items()})
    summary["outputs"] = {
        "rerun": rrd.name,
        "report": "report/report.html",
        "metrics": "metrics.json",
        "summary": "summary.txt",
    }
    table = format_summary(summary)
    (out / "summary.json").write_text(json.dumps(summary, indent=1, default=float))
    (out / "summary.txt").write_text(table + "\n")
    write_html_report(report, summary, images, table)
    return MainJobResult(out, summary, table, seconds)
