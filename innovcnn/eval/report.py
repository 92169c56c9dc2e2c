"""Reports: per-object tables in the layout of the paper's tables (JSON and Markdown), curves of ADD(-S) and
SD against the interpolation distance rho = alpha * t (matplotlib, optional), overlay PNGs with the 3D box
of the ground truth in green and of the estimate in blue, and the ablation table from pipeline variants.
"""

from __future__ import annotations

import io
import json
import logging
from pathlib import Path

import cv2
import numpy as np

from datagen.bop.files import atomic_write_bytes
from datagen.geometry import project_points
from datagen.tools.inspection import box_corners, draw_box

from ..errors import InnovcnnError
from ..nets.budget import format_budget

log = logging.getLogger(__name__)

__all__ = ["summarize", "add_auc", "error_statistics", "write_report", "write_overlays", "markdown_tables",
           "ablation_markdown", "plot_curves", "OutputError", "write_file", "encode_png"]


class OutputError(InnovcnnError):
    """An output file (report, curves, overlay, predictions) cannot be written; one line naming the file."""


def write_file(path: str | Path, data: bytes | str, error: type = OutputError,
               name: str | Path | None = None) -> Path:
    """Write ``data`` (str as UTF-8) to ``path`` atomically (:func:`datagen.bop.files.atomic_write_bytes`): a failure
    (a full disk, a read-only folder) leaves the previous file as it was, or none, and no temporary file, and
    raises ``error`` naming ``name`` (default ``path``), the file the user knows."""
    path = Path(path)
    try:
        atomic_write_bytes(path, data.encode("utf-8") if isinstance(data, str) else data)
    except OSError as exc:                 # the helper has removed its temporary file
        raise error(f"{name or path}: cannot be written ({exc.strerror or exc})") from None
    return path


def encode_png(img: np.ndarray, path: str | Path) -> bytes:
    """The PNG bytes of a BGR image (``path``: the file it is for, named if encoding fails)."""
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise OutputError(f"{path}: the image cannot be encoded as PNG")
    return buf.tobytes()

GREEN, BLUE = (0, 200, 0), (255, 80, 0)   # BGR


def _acc(rows: list, key: str) -> float:
    return 100.0 * float(np.mean([bool(r[key]) for r in rows])) if rows else float("nan")


AUC_MAX_D = 0.5      # the ADD(-S) accuracy curve runs over thresholds 0 .. 0.5 d


def add_auc(errors_d: list, max_d: float = AUC_MAX_D, steps: int = 1000) -> float:
    """Area under the ADD(-S) accuracy curve, thresholds 0 .. ``max_d`` (fractions of the diameter),
    normalised to [0, 1]: the mean over images of max(0, 1 - e / max_d), a failed pose counting as e = inf
    (the curve's exact area; YCB-Video papers report ADD-S AUC this way, there up to 10 cm)."""
    e = np.asarray([np.inf if v is None else float(v) for v in errors_d], np.float64)
    if not len(e):
        return float("nan")
    return float(np.mean(np.clip(1.0 - e / max_d, 0.0, 1.0)))


def error_statistics(rows: list, diameter: float) -> dict:
    """AUC of ADD(-S) (0 .. 0.5 d), the median ADD(-S) in mm and in d (failures count as infinite), and
    the median voted-keypoint error in px at the network's resolution and at the source's."""
    add = [np.inf if r.get("add") is None else float(r["add"]) for r in rows]
    med = float(np.median(add)) if add else float("nan")
    out = {"auc": add_auc([a / diameter for a in add]), "median_add_mm": med, "median_add_d": med / diameter}
    for key in ("kpt_err", "kpt_err_src"):
        v = [float(r[key]) for r in rows if r.get(key) is not None and np.isfinite(r[key])]
        out["median_" + key] = float(np.median(v)) if v else float("nan")
    return out


def summarize(result: dict) -> dict:
    """Accuracies (percent) of one object's :func:`innovcnn.eval.evaluate.evaluate_object` result."""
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
                     "sd": float(np.mean(sd)) if sd else None, "failures": fails,
                     **error_statistics(rows, result["diameter"])}
    if "innov" in out:
        out["improvement"] = {k: out["innov"][k] - out["pvnet"][k] for k in ("add_s", "proj", "auc")}
    if result.get("curve"):
        out["curve"] = result["curve"]
    out["budget"] = result.get("budget") or {}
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
        lines += budget_lines(summaries, names, has_innov)
    lines += ["### Errors (AUC of ADD(-S) over 0 .. 0.5 d; medians count failed poses as infinite)", "",
              "| Object | model | ADD(-S) AUC | median ADD(-S) mm | median ADD(-S) / d | median keypoint error px "
              "(network) | (source) |", "|---|---|---|---|---|---|---|"]
    for s in summaries:
        label = names.get(s["obj_id"], str(s["obj_id"])) + ("*" if s["symmetric"] else "")
        for name, col in (("pvnet", "PVNet"), ("innov", "PVNet + Innovation")):
            if name in s:
                e = s[name]
                lines.append(f"| {label} | {col} | {_fmt(e['auc'])} | {_fmt(e['median_add_mm'])} | "
                             f"{_fmt(e['median_add_d'])} | {_fmt(e['median_kpt_err'])} | "
                             f"{_fmt(e['median_kpt_err_src'])} |")
    lines.append("")
    lines += budget_lines(summaries, names, has_innov)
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


def budget_lines(summaries: list, names: dict | None, has_innov: bool) -> list[str]:
    """The training budget of the figures above, one line per object and model (steps, minutes, units, threads,
    precision, CPU), so that no accuracy is read without it."""
    out = []
    for s in summaries:
        label = (names or {}).get(s["obj_id"], str(s["obj_id"]))
        b = s.get("budget") or {}
        out.append(f"Trained: {label}: PVNet {format_budget(b.get('pvnet'))}" +
                   (f"; Innovation CNN {format_budget(b.get('innov'))}" if has_innov else "") + ".")
    return out + [""]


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
    finish_figure(fig, axes, path)
    return True


def finish_figure(fig, axes, path: Path, dpi: int = 120) -> None:
    """Grid and legend on each of ``axes``, then ``fig`` closed and saved to ``path`` (folders made) atomically
    (:func:`write_file`: a failed write keeps the previous file)."""
    import matplotlib.pyplot as plt
    for a in axes:
        a.grid(alpha=0.3)
        a.legend()
    fig.tight_layout()
    buf = io.BytesIO()
    try:
        fig.savefig(buf, dpi=dpi, format=Path(path).suffix.lstrip(".") or "png")
    finally:
        plt.close(fig)
    write_file(path, buf.getvalue())


def write_overlays(overlays: list, obj, out_dir: Path, obj_id: int) -> list:
    """One PNG per sample: the test image at its full resolution, one panel per recorded iteration, with the
    ground truth's 3D box in green, the estimate's in blue, the true keypoints as green dots and the voted
    ones as blue crosses, each written atomically (:func:`write_file`). ``overlays``: dicts {"image" (H, W, 3)
    uint8 RGB, "K" (3, 3) source camera, "gt" (R, t), "steps" [(t, pose dict)], "kpts" [(t, (K, 2) voted
    keypoints, source px)], "kpts_gt"}."""
    out_dir.mkdir(parents=True, exist_ok=True)
    corners = box_corners(obj.info)
    paths = []
    for i, ov in enumerate(overlays):
        base = cv2.cvtColor(np.ascontiguousarray(ov["image"]), cv2.COLOR_RGB2BGR)
        R_gt, t_gt = ov["gt"]
        K = np.asarray(ov["K"], np.float64)
        lw = max(1, round(base.shape[0] / 240))
        panels = []
        for (t, pose), (_, kp) in zip(ov["steps"], ov["kpts"]):
            img = base.copy()
            draw_box(img, project_points(corners, R_gt, t_gt, K), GREEN, lw)
            if pose["R"] is not None:
                draw_box(img, project_points(corners, pose["R"], pose["t"], K), BLUE, lw)
            for x, y in np.asarray(ov["kpts_gt"], np.float64):
                if np.isfinite(x) and np.isfinite(y):
                    cv2.circle(img, (int(round(x)), int(round(y))), 2 * lw, GREEN, -1, cv2.LINE_AA)
            for x, y in np.asarray(kp, np.float64):
                if np.isfinite(x) and np.isfinite(y) and abs(x) < 1e5 and abs(y) < 1e5:
                    cv2.drawMarker(img, (int(round(x)), int(round(y))), BLUE, cv2.MARKER_CROSS, 6 * lw, lw)
            cv2.putText(img, f"t={t}", (8, 24 * lw), cv2.FONT_HERSHEY_SIMPLEX, 0.6 * lw, (255, 255, 255), lw,
                        cv2.LINE_AA)
            panels.append(img)
        p = out_dir / f"obj_{obj_id:06d}_{i:03d}.png"
        paths.append(write_file(p, encode_png(np.concatenate(panels, axis=1), p)))
    written = {q.name for q in paths}        # an earlier evaluation's further overlays of this object go
    for q in out_dir.glob(f"obj_{obj_id:06d}_[0-9][0-9][0-9].png"):
        if q.name not in written:
            q.unlink()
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
    """results.json (summaries, settings, per-image rows), report.md (tables, settings) and curves.png, each
    written atomically: a failed write (a full disk) keeps the previous file and raises :class:`OutputError`."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    summaries = [summarize(r) for r in results]
    per_image = {str(r["obj_id"]): {k: [{kk: vv for kk, vv in row.items()} for row in (r.get(k) or [])]
                                    for k in ("pvnet", "innov")} for r in results}
    write_file(out_dir / "results.json", json.dumps(_plain({"settings": settings, "objects": summaries,
                                                            "per_image": per_image}), indent=1))
    md = ["# Evaluation report", ""]
    sc = settings.get("scored")
    if sc:
        what = [f"split `{sc['split']}` of `{sc['root']}`" + (" (generated)" if sc.get("generated") else ""),
                f"instances with visib_fract >= {sc['min_visib_fract']:g}"]
        if sc.get("test_targets"):
            what.append(f"images of `{sc['test_targets']}`")
        for oid, f in (sc.get("image_lists") or {}).items():
            what.append(f"object {oid}: images of `{f}`")
        md += ["Scored: " + "; ".join(what) + ".", ""]
    md += [markdown_tables(summaries, names)]
    if plot_curves(summaries, out_dir / "curves.png", names):
        md += ["![ADD(-S) and SD against rho](curves.png)", ""]
    md += ["## Settings", "", "```", json.dumps(_plain(settings), indent=1), "```", ""]
    write_file(out_dir / "report.md", "\n".join(md))
    return {"summaries": summaries, "report": str(out_dir / "report.md")}
