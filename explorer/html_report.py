"""The main job's HTML report: one self-contained folder (report.html beside its PNGs, no
scripts, no network), so it can be copied, zipped or opened from a file manager as is."""

from __future__ import annotations

import html
from collections.abc import Sequence
from pathlib import Path
from typing import Any

CSS = """
body { font-family: system-ui, sans-serif; margin: 2em auto; max-width: 1200px; color: #222; }
table { border-collapse: collapse; margin: 0.5em 0 1.5em; }
th, td { border: 1px solid #ccc; padding: 0.2em 0.6em; text-align: right; }
th:first-child, td:first-child { text-align: left; }
figure { display: inline-block; margin: 0.5em; vertical-align: top; max-width: 48%; }
figure.wide { max-width: 100%; }
figure img { max-width: 100%; border: 1px solid #ddd; }
figcaption { font-size: 0.85em; color: #555; }
.note { background: #fff7e0; border-left: 4px solid #e0a000; padding: 0.5em 1em; }
pre { background: #f6f6f6; padding: 1em; overflow-x: auto; font-size: 0.8em; }
"""


def _cell(v: Any, fmt: str = ".3f") -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return format(v, fmt)
    return html.escape(str(v))


def _table(head: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    th = "".join(f"<th>{html.escape(h)}</th>" for h in head)
    body = "".join("<tr>" + "".join(f"<td>{_cell(v)}</td>" for v in row) + "</tr>" for row in rows)
    return f"<table><thead><tr>{th}</tr></thead><tbody>{body}</tbody></table>"


def write_html_report(
    folder: Path, summary: dict[str, Any], images: Sequence[tuple[str, str]], text_summary: str = ""
) -> Path:
    """Write folder/report.html. images: (file name inside folder, caption); summary: the
    main job's summary dict (segmenter, evaluation, counts, bytes, link, inspector_poses)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    ev = summary["evaluation"]
    fidelity_rows = []
    for name, s in [*ev["per_mineral"].items(), ("overall", ev["overall"])]:
        fidelity_rows.append(
            [
                name,
                s["n_pred"],
                s["n_truth"],
                s["true_positives"],
                s["precision"],
                s["recall"],
                s["centroid_error_m"]["median"],
                s["normal_error_deg"]["median"],
                s["iou"]["median"],
            ]
        )
    b = summary["bytes"]
    bytes_rows = [
        ["raw semantic cloud (every projected point)", f"{b['raw_semantic_cloud']:,}", "1x"],
        [
            "bundle: scene graph + polygons",
            f"{b['bundle_graph_and_polygons']:,}",
            f"{b['raw_over_bundle']:,.0f}x smaller",
        ],
        [
            "map tiles (compressed, sent once)",
            f"{b['map_tiles_compressed']:,}",
            f"{b['map_compression']:.1f}x smaller than float32 ({b['map_raw_float32']:,} B)",
        ],
        [
            "bundle + map",
            f"{b['bundle_graph_and_polygons'] + b['map_tiles_compressed']:,}",
            f"{b['raw_over_bundle_and_map']:,.0f}x smaller",
        ],
    ]
    link = summary["link"]
    link_rows = [
        [
            s.get("node", "?"),
            s.get("received", 0),
            s.get("sent", 0),
            f"{s.get('bytes_in', 0):,}",
            f"{s.get('bytes_out', 0):,}",
            s.get("max_lag_s", 0.0),
            ", ".join(f"{k}: {v}" for k, v in (s.get("errors") or {}).items()) or "-",
        ]
        for s in [*link["nodes"].values(), link["inspector"]]
    ]
    pose_rows = [
        [
            p["order"],
            p["deposit"],
            p["area"],
            "({:.2f}, {:.2f}, {:.2f})".format(*p["position"]),
            "({:.2f}, {:.2f}, {:.2f})".format(*p["heading"]),
            p["viewpoints"],
        ]
        for p in summary["inspector_poses"]
    ]
    area_rows = [
        [a["area"], a["priority_rank"] + 1, a["deposits"], a["density"], a["inspector"]]
        for a in summary.get("areas", [])
    ]
    figures = "".join(
        f'<figure class="{"wide" if i == 0 else ""}"><img src="{html.escape(name)}" '
        f'alt="{html.escape(name)}"><figcaption>{html.escape(caption)}</figcaption></figure>'
        for i, (name, caption) in enumerate(images)
    )
    seconds = summary.get("seconds", {})
    timing_rows = [[k, v] for k, v in seconds.items() if isinstance(v, float)]
    page = f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>Mission report</title><style>{CSS}</style></head>
<body>
<h1>Mission report: Explorer to Inspector handover</h1>
<p class="note"><b>Segmenter:</b> {html.escape(summary["segmenter"])}</p>
<p>Recording: <code>{html.escape(summary["recording"])}</code>. Bundle v{summary["bundle_version"]} as received by the Inspector
({"identical to the one the Explorer sent" if summary["received_equals_sent"] else "<b>differs from the one the Explorer sent</b>"}).
Rerun recording: <code>../{html.escape(summary.get("outputs", {}).get("rerun", "mission.rrd"))}</code> (open with <code>rerun FILE</code>).</p>
<h2>Deposits found vs ground truth</h2>
{_table(["class", "pred", "truth", "TP", "precision", "recall", "centroid err m", "normal err deg", "IoU"], fidelity_rows)}
<p>Medians over matched deposits. Matching: {html.escape(ev["rule"])}, gate {ev["gate_m"]} m (docs/evaluation.md).</p>
<h2>Pictures</h2>
{figures}
<h2>Scene graph areas</h2>
{_table(["area", "priority", "deposits", "density", "inspector"], area_rows)}
<h2>Bytes</h2>
{_table(["what", "bytes", "vs raw"], bytes_rows)}
<h2>Link (separate processes and Zenoh sessions on loopback, {html.escape(link["endpoint"])})</h2>
{_table(["process", "received", "sent", "bytes in", "bytes out", "max lag s", "errors"], link_rows)}
<p>Inspector fetched {link["inspector"].get("fetched", 0)} chunks; planned bundle versions {html.escape(str(link["inspector"].get("planned_versions")))}.</p>
<h2>Inspector stand-off poses (visit order)</h2>
{_table(["#", "deposit", "area", "position m", "heading", "viewpoints"], pose_rows)}
<h2>Timings (s)</h2>
{_table(["step", "seconds"], timing_rows)}
<h2>Summary as printed</h2>
<pre>{html.escape(text_summary)}</pre>
</body></html>
"""
    path = folder / "report.html"
    path.write_text(page)
    return path
