"""Reports: per-object tables in the layout of the paper's tables (JSON and Markdown), curves of ADD(-S) and
SD against the interpolation distance rho = alpha * t (matplotlib, optional), overlay PNGs with the 3D box
of the ground truth in green and of the estimate in blue, and the ablation table from pipeline variants.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import cv2
import numpy as np

from datagen.inspection import box_corners, draw_box
from datagen.writer import project_points

log = logging.getLogger(__name__)

__all__ = ["summarize", "write_report", "write_overlays", "markdown_tables", "ablation_markdown", "plot_curves"]

GREEN, BLUE = (0, 200, 0), (255, 80, 0)   # BGR


def _acc(rows: list, key: str) -> float:
    return 100.0 * float(np.mean([bool(r[key]) for r in rows])) if rows else float("nan")


def summarize(result: dict) -> dict:
    """Accuracies (percent) of one object's :func:`innovcnn.evaluate.evaluate_object` result."""
    out = {"obj_id": result["obj_id"], "images": result["images"], "symmetric": result["symmetric"]}
    for name in ("pvnet", "innov"):
        rows = result.get(name)
        if rows is None:
            continue
        fails: dict = {}
        for r in rows:
            if r["reason"]:
                key = r["reason"].split(":")[0]
                fails[key] = fails.get(key, 0) + 1
        sd = [r["sd"] for r in rows if r["sd"] is not None and np.isfinite(r["sd"])]
        out[name] = {"add_s": _acc(rows, "add_ok"), "proj": _acc(rows, "proj_ok"),
                     "sd": float(np.mean(sd)) if sd else None, "failures": fails}
    if "innov" in out:
        out["improvement"] = {"add_s": out["innov"]["add_s"] - out["pvnet"]["add_s"],
                              "proj": out["innov"]["proj"] - out["pvnet"]["proj"]}
    if result.get("curve"):
        out["curve"] = result["curve"]
    return out


def _fmt(v) -> str:
    return "-" if v is None or (isinstance(v, float) and not np.isfinite(v)) else f"{v:.2f}"


def markdown_tables(summaries: list, names: dict | None = None) -> str:
    """The paper's two tables (ADD(-S) and 2D projection, percent correct), objects as rows plus the average,
    with PVNet, PVNet + Innovation and the improvement as columns."""
    names = names or {}
    has_innov = any("innov" in s for s in summaries)
    lines = []
    for metric, title in (("add_s", "ADD(-S) (% of poses within 10% of the diameter)"),
                          ("proj", "2D projection (% of poses within 5 px)")):
        lines += [f"### {title}", ""]
        head = "| Object | PVNet |" + (" PVNet + Innovation | Improvement |" if has_innov else "")
        lines += [head, "|" + "---|" * (4 if has_innov else 2)]
        for s in summaries:
            label = names.get(s["obj_id"], str(s["obj_id"])) + ("*" if s["symmetric"] else "")
            row = f"| {label} | {_fmt(s['pvnet'][metric])} |"
            if has_innov:
                row += f" {_fmt(s['innov'][metric])} | {_fmt(s['improvement'][metric]):>s} |"
            lines.append(row)
        avg_p = float(np.mean([s["pvnet"][metric] for s in summaries]))
        row = f"| **Average** | {_fmt(avg_p)} |"
        if has_innov:
            avg_i = float(np.mean([s["innov"][metric] for s in summaries]))
            row += f" {_fmt(avg_i)} | {_fmt(avg_i - avg_p)} |"
        lines += [row, ""]
    if has_innov:
        lines += ["### State Distance (mean over PVNet's predicted mask; lower is better)", "",
                  "| Object | PVNet X(0) | after refinement | change |", "|---|---|---|---|"]
        for s in summaries:
            label = names.get(s["obj_id"], str(s["obj_id"]))
            a, b = s["pvnet"]["sd"], s["innov"]["sd"]
            change = f"{100.0 * (b - a) / a:+.1f}%" if a and b is not None else "-"
            lines.append(f"| {label} | {_fmt(a)} | {_fmt(b)} | {change} |")
        lines.append("")
    lines.append("\\* symmetric object, scored with ADD-S.")
    return "\n".join(lines) + "\n"


def ablation_markdown(variants: dict) -> str:
    """Mean ADD(-S) of pipeline variants: {variant name: {"settings": {...}, "add_s": float}}."""
    keys = sorted({k for v in variants.values() for k in v.get("settings", {})})
    lines = ["| Variant | " + " | ".join(keys) + " | ADD(-S) |", "|" + "---|" * (len(keys) + 2)]
    for name, v in variants.items():
        cells = [str(v.get("settings", {}).get(k, "")) for k in keys]
        lines.append(f"| {name} | " + " | ".join(cells) + f" | {_fmt(v['add_s'])} |")
    return "\n".join(lines) + "\n"


def plot_curves(summaries: list, path: Path, names: dict | None = None) -> bool:
    """ADD(-S) accuracy and SD against rho per object, from the measured curves. Returns False (with a
    warning) when matplotlib is not installed."""
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        log.warning("matplotlib is not installed (pip install 'innovcnn[plots]'): no curve plots")
        return False
    curves = [s for s in summaries if s.get("curve")]
    if not curves:
        return False
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for s in curves:
        c = s["curve"]
        label = (names or {}).get(s["obj_id"], str(s["obj_id"]))
        axes[0].plot(c["rho"], c["add_acc"], label=label)
        sd0 = c["sd"][0] if c["sd"] and c["sd"][0] else 1.0
        axes[1].plot(c["rho"], [100.0 * (1 - v / sd0) for v in c["sd"]], label=label)
    axes[0].set_xlabel("interpolation distance rho = alpha t")
    axes[0].set_ylabel("ADD(-S) %")
    axes[1].set_xlabel("interpolation distance rho = alpha t")
    axes[1].set_ylabel("SD decrease %")
    for a in axes:
        a.grid(alpha=0.3)
        a.legend()
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return True


def write_overlays(overlays: list, obj, out_dir: Path, obj_id: int) -> list:
    """One PNG per sample: the image at the evaluation resolution, upscaled x2, one panel per recorded
    iteration, with the ground truth's 3D box in green and the estimate's in blue."""
    out_dir.mkdir(parents=True, exist_ok=True)
    corners = box_corners(obj.info)
    paths = []
    for i, (sample, K, (R_gt, t_gt), steps) in enumerate(overlays):
        base = cv2.cvtColor(sample["img_raw"].permute(1, 2, 0).numpy(), cv2.COLOR_RGB2BGR)
        s = 2
        panels = []
        for t, pose in steps:
            img = cv2.resize(base, None, fx=s, fy=s, interpolation=cv2.INTER_LINEAR)
            Ks = np.diag([s, s, 1.0]) @ np.array([[1, 0, 0.5], [0, 1, 0.5], [0, 0, 1]]) @ K
            Ks[:2, 2] -= 0.5
            draw_box(img, project_points(corners, R_gt, t_gt, Ks), GREEN, 1)
            if pose["R"] is not None:
                draw_box(img, project_points(corners, pose["R"], pose["t"], Ks), BLUE, 1)
            cv2.putText(img, f"t={t}", (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
            panels.append(img)
        p = out_dir / f"obj_{obj_id:06d}_{i:03d}.png"
        cv2.imwrite(str(p), np.concatenate(panels, axis=1))
        paths.append(p)
    return paths


def _plain(o):
    if isinstance(o, dict):
        return {str(k): _plain(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_plain(v) for v in o]
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    return o


def write_report(results: list, out_dir: str | Path, settings: dict, names: dict | None = None) -> dict:
    """results.json (summaries, settings, per-image rows), report.md (tables, settings) and curves.png."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    summaries = [summarize(r) for r in results]
    per_image = {str(r["obj_id"]): {k: [{kk: vv for kk, vv in row.items()} for row in (r.get(k) or [])]
                                    for k in ("pvnet", "innov")} for r in results}
    (out_dir / "results.json").write_text(json.dumps(_plain({"settings": settings, "objects": summaries,
                                                             "per_image": per_image}), indent=1))
    md = ["# Evaluation report", "", markdown_tables(summaries, names)]
    if plot_curves(summaries, out_dir / "curves.png", names):
        md += ["![ADD(-S) and SD against rho](curves.png)", ""]
    md += ["## Settings", "", "```", json.dumps(_plain(settings), indent=1), "```", ""]
    (out_dir / "report.md").write_text("\n".join(md))
    return {"summaries": summaries, "report": str(out_dir / "report.md")}
