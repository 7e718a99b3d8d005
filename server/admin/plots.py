"""A run's success-rate curve as a PNG, from the evaluations (RunMetric rows) its worker posted. matplotlib's
object API with the Agg canvas: no pyplot state, so concurrent requests (threads) do not share a figure."""

from __future__ import annotations

import io
from collections.abc import Sequence

from server.runs.models import RunMetric


def success_curve_png(metrics: Sequence[RunMetric], title: str) -> bytes:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6.4, 3.6), dpi=100, layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    ax.set_title(title, fontsize=10)
    ax.set_xlabel("environment steps")
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(-3, 103)  # the trainer reports success in percent
    ax.grid(alpha=0.3)
    if metrics:
        steps = [m.step for m in metrics]
        ax.plot(steps, [m.success_rate for m in metrics], color="tab:red", marker="o", ms=3, label="success rate")
        fb = ax.twinx()
        fb.step(
            steps, [m.feedback_used for m in metrics], where="post", color="0.5", ls="--", lw=1, label="feedback used"
        )
        fb.set_ylabel("feedback used", color="0.4")
        fb.set_ylim(bottom=0)
        handles = ax.get_legend_handles_labels()[0] + fb.get_legend_handles_labels()[0]
        ax.legend(handles=handles, loc="upper left", fontsize=8)
    else:
        ax.text(0.5, 0.5, "no evaluations yet", transform=ax.transAxes, ha="center", va="center", color="0.4")
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    return buf.getvalue()
