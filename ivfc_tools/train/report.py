"""Write evaluation outputs: ``metrics.json``, ``metrics.md`` (the paper's table) and ``curves.png``.

Input is the dict of ``metrics.evaluate``. Every file is written to a temp name in ``out_dir`` and renamed when
complete, so an interrupted report never leaves a half-written file.
"""
from __future__ import annotations

import json
from pathlib import Path

from ivfc_tools import fsutil
from ivfc_tools.train.metrics import METRIC_KEYS, PROTOCOL_TITLES

PASS_TITLES = {"scale_agnostic": "Scale-agnostic", "absolute": "Absolute (metric scale)"}


def _fmt(v) -> str:
    return "–" if v is None else f"{v:.1f}"


def _table(rows: dict[str, dict], pass_name: str, first_col: str) -> list[str]:
    keys = list(METRIC_KEYS[pass_name])
    lines = [f"| {first_col} | " + " | ".join(keys) + " |", "|---|" + "---:|" * len(keys)]
    for name, values in rows.items():
        lines.append(f"| {name} | " + " | ".join(_fmt(values.get(k)) for k in keys) + " |")
    return lines


def markdown(metrics: dict, title: str = "ivfc evaluation", name: str = "ours",
             rows: dict[str, dict] | None = None) -> str:
    """The report as markdown: per pass, one table of the means (``name`` and every entry of ``rows``), then the
    per-class table of ``metrics``. Values in percent; a pass absent from a row shows dashes."""
    named = {name: metrics, **(rows or {})}
    counts = metrics.get("counts", {})
    lines = [f"# {title}", ""]
    if metrics.get("protocol"):
        lines += [f"Protocol: `{metrics['protocol']}`, {PROTOCOL_TITLES[metrics['protocol']]}.", ""]
    if counts:
        pc = counts.get("per_class", {})
        gts = ", ".join(f"{c} {v['gt']}" for c, v in pc.items() if v["gt"])
        lines += [f"{counts.get('images', 0)} images; GT instances: {gts or 'none'}.", ""]
    for pass_name in ("scale_agnostic", "absolute"):
        if not any(m.get(pass_name) for m in named.values()):
            continue
        means = {n: (m.get(pass_name) or {}).get("mean") or {} for n, m in named.items()}
        n_cls = len((metrics.get(pass_name) or {}).get("per_class", {}))
        lines += [f"## {PASS_TITLES[pass_name]}: mAP (%) over {n_cls} classes", ""]
        lines += _table(means, pass_name, "method") + [""]
        if metrics.get(pass_name):
            lines += [f"### {PASS_TITLES[pass_name]}: per class ({name})", ""]
            lines += _table(metrics[pass_name]["per_class"], pass_name, "class") + [""]
    return "\n".join(lines)


def plot_curves(metrics: dict, path, title: str = "ivfc evaluation") -> None:
    """``curves.png``: per pass a row of AP vs IoU, vs rotation (no shift limit), vs shift (no rotation limit)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    passes = [p for p in ("scale_agnostic", "absolute") if p in metrics.get("curves", {})]
    fig, axes = plt.subplots(len(passes), 3, figsize=(13, 3.6 * len(passes)), squeeze=False)
    for row, pass_name in zip(axes, passes):
        c = metrics["curves"][pass_name]
        unit = c["shift_unit"]
        shift_x = [x for x in c["shift_thresholds"] if x is not None]
        panels = [("iou", c["iou_thresholds"], "3D IoU" if pass_name == "absolute" else "normalized 3D IoU"),
                  ("degree", c["degree_thresholds"][:-1], "rotation error (°)"),
                  ("shift", shift_x, f"translation error ({'t/s, d' if unit == 'd' else 'cm'})")]
        for ax, (kind, xs, label) in zip(row, panels):
            for cls, ys in c[kind].items():
                mean = cls == "mean"
                ax.plot(xs, ys[: len(xs)], label=cls, lw=2.5 if mean else 1.2, color="k" if mean else None)
            ax.set_xlabel(label)
            ax.set_ylabel("AP (%)")
            ax.set_ylim(0, 102)
            ax.grid(alpha=0.3)
            ax.set_title(f"{PASS_TITLES[pass_name]}: AP vs {kind}")
        row[0].legend(fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    with fsutil.atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=100)
    plt.close(fig)


def write_report(metrics: dict, out_dir, title: str = "ivfc evaluation", rows: dict[str, dict] | None = None,
                 name: str = "ours") -> dict[str, Path]:
    """Write ``metrics.json``, ``metrics.md`` and ``curves.png`` into ``out_dir``; returns their paths.

    metrics : ``metrics.evaluate`` output (its 1-D curves are small and kept in the JSON under ``"curves"``).
    rows : extra named metrics dicts (e.g. ``{"untrained": ...}``) shown as further rows of the markdown tables
    and stored in the JSON under ``"rows"`` (their means only); ``name`` labels ``metrics``' own row.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    doc = {"title": title, "name": name, **metrics}
    if rows:
        doc["rows"] = {n: {p: (m.get(p) or {}).get("mean") for p in ("scale_agnostic", "absolute")}
                       for n, m in rows.items()}
    paths = {"json": out / "metrics.json", "md": out / "metrics.md", "png": out / "curves.png"}
    fsutil.write_text(paths["json"], json.dumps(doc, indent=1, allow_nan=False) + "\n")
    fsutil.write_text(paths["md"], markdown(metrics, title, name, rows) + "\n")
    plot_curves(metrics, paths["png"], title)
    return paths
