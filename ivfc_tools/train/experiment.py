"""The paper's Fig. 4 experiment: pose regressed by the Patch-PnP head alone from ground-truth NOCS vs IVFC vs Ball
maps (``--oracle``), each trained with the same budget and seed, evaluated on the same test shards.

Output ``OUT/<map>/`` (run dir + ``eval/``) per map, ``OUT/oracle.json`` (scale-agnostic means per map and the
curves), ``OUT/oracle.md`` (table) and ``OUT/oracle.png`` (mAP vs rotation threshold and vs t/s threshold, as Fig. 4).
"""
from __future__ import annotations

import json
from pathlib import Path

from .. import fsutil
from .evaluate import evaluate_checkpoint
from .report import markdown
from .trainer import TrainConfig, train

MAPS = ("nocs", "ivfc", "ball")
COLORS = {"nocs": "red", "ivfc": "blue", "ball": "green"}
LABELS = {"nocs": "NOCS", "ivfc": "IVFC", "ball": "Ball"}


def plot_oracle(metrics: dict[str, dict], path) -> None:
    """Fig. 4: mean AP vs rotation threshold (no t limit) and vs normalized translation threshold (no R limit)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    for m, met in metrics.items():
        c = met["curves"]["scale_agnostic"]
        deg = c["degree_thresholds"][:-1]
        shift = [x for x in c["shift_thresholds"] if x is not None]
        axes[0].plot(deg, c["degree"]["mean"][: len(deg)], color=COLORS.get(m), label=f"GT {LABELS[m]} map")
        axes[1].plot(shift, c["shift"]["mean"][: len(shift)], color=COLORS.get(m), label=f"GT {LABELS[m]} map")
    axes[0].set_xlabel("rotation error threshold (°)")
    axes[1].set_xlabel("translation error threshold (t/s, fraction of d)")
    for ax in axes:
        ax.set_ylabel("mAP (%)")
        ax.set_ylim(0, 102)
        ax.grid(alpha=0.3)
        ax.legend()
    fig.suptitle("Pose from ground-truth coordinate maps (oracle pose head)")
    fig.tight_layout()
    with fsutil.atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=100)
    plt.close(fig)


def run_oracle(shards, test, out, maps=MAPS, progress: bool = True, **train_options) -> dict[str, dict]:
    """Train and evaluate one oracle pose head per map; returns map -> metrics. ``train_options`` as TrainConfig
    (preset, epochs/iters, batch_size, lr, workers, seed, ...), the same for every map."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    resume = train_options.pop("resume", False)
    metrics = {}
    for m in maps:
        run = train(TrainConfig(shards=shards, out=str(out / m), oracle=m, **train_options), progress=progress,
                    resume=resume)
        metrics[m] = evaluate_checkpoint(run, test, run / "eval", progress=progress)
    first, *rest = maps
    text = markdown(metrics[first], title="Oracle: pose from GT maps (same budget, scale-agnostic)",
                    name=f"GT {first}", rows={f"GT {m}": metrics[m] for m in rest})
    fsutil.write_text(out / "oracle.md", text + "\n")
    doc = {m: {"scale_agnostic": met["scale_agnostic"]["mean"], "curves": met["curves"]["scale_agnostic"]}
           for m, met in metrics.items()}
    fsutil.write_text(out / "oracle.json", json.dumps(doc, indent=1) + "\n")
    plot_oracle(metrics, out / "oracle.png")
    return metrics
