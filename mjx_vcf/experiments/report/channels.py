"""The counterfactual channels of a grid's CF cells: proposals, accepted forks and the CF share of
stored episodes over training, read from the trainer's logs, drawn, and summarised for RESULTS.md.
"""

from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from mjx_vcf.experiments.report.cell_results import CellResult
from mjx_vcf.experiments.report.figures import figure_title, pyplot, save_figure
from mjx_vcf.experiments.report.tables import md_table
from mjx_vcf.host.runlog import read_train

CF_KEYS = ("cf_proposals", "cf_accepted", "cf_buffer_share")


@dataclasses.dataclass
class ChannelCurve:
    """A counterfactual cell's channel over training (per seed, one point per logged chunk)."""

    env: str
    label: str
    steps: np.ndarray  # [K]
    proposals: np.ndarray  # [K, seeds] forks given proposals per round
    accepted: np.ndarray  # [K, seeds] forks with an accepted candidate per round
    buffer_share: np.ndarray  # [K, seeds] CF episodes / stored episodes at the chunk's end

    @property
    def acceptance(self) -> np.ndarray:
        """[K, seeds] accepted / proposed (NaN where nothing was proposed: cold start)."""
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(self.proposals > 0, self.accepted / self.proposals, np.nan)

    def overall_acceptance(self) -> float:
        total = float(np.sum(self.proposals))
        return float(np.sum(self.accepted)) / total if total > 0 else math.nan


def channel_curves(results: Sequence[CellResult]) -> list[ChannelCurve]:
    """Every cell that logged counterfactual-channel metrics (the CF methods)."""
    curves = []
    for r in results:
        path = os.path.join(r.run_dir, "metrics.jsonl")
        if not os.path.exists(path):
            continue
        steps, v = read_train(r.run_dir, CF_KEYS)
        if len(steps):
            curves.append(
                ChannelCurve(
                    r.cell["env"], r.label, steps, v["cf_proposals"], v["cf_accepted"], v["cf_buffer_share"]
                )
            )
    return curves


def plot_channels(grid: Mapping[str, Any], curves: Sequence[ChannelCurve], stem: str) -> list[str]:
    """Acceptance rate and CF buffer share over training: rows envs, columns the two measures;
    mean over seeds bold, each seed thin (the cold-start "signal extinction" shows as gaps)."""
    plt = pyplot()
    envs = [e for e in grid["envs"] if any(c.env == e for c in curves)]
    labels = list(dict.fromkeys(c.label for c in curves))
    colors = plt.get_cmap("tab10")
    fig, axes = plt.subplots(len(envs), 2, figsize=(9, 2.4 * len(envs) + 0.6), squeeze=False)
    for e, env in enumerate(envs):
        for c in (c for c in curves if c.env == env):
            col = colors(labels.index(c.label) % 10)
            for j, values in enumerate((c.acceptance, c.buffer_share)):
                ax = axes[e, j]
                ax.plot(c.steps, values, color=col, alpha=0.3, lw=0.7)
                # Mean over the seeds that proposed anything (NaN where none did: cold start).
                counts = np.sum(np.isfinite(values), axis=1)
                mean = np.where(counts > 0, np.nansum(values, axis=1) / np.maximum(counts, 1), np.nan)
                ax.plot(c.steps, mean, color=col, lw=1.6, label=c.label)
        for j, name in enumerate(
            ("acceptance rate (accepted / proposed forks)", "CF share of stored episodes")
        ):
            ax = axes[e, j]
            ax.set_title(f"{env}: {name}", fontsize=8)
            ax.set_ylim(-0.02, 1.02)
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7, frameon=False)
    for j in range(2):
        axes[-1, j].set_xlabel("env steps per seed")
    fig.suptitle(figure_title(grid, "counterfactual channels (seeds thin, mean bold)"), fontsize=9)
    fig.tight_layout()
    paths = save_figure(fig, stem)
    plt.close(fig)
    return paths


def channels_section(curves: Sequence[ChannelCurve]) -> list[str]:
    """RESULTS.md's "Counterfactual channels" section (no lines when no cell logged a channel)."""
    if not curves:
        return []
    rows = []
    for c in curves:
        last = c.buffer_share[-1]
        rows.append(
            [
                c.env,
                c.label,
                f"{float(np.mean(c.proposals)):.2f}",
                f"{c.overall_acceptance():.3f}"
                if not math.isnan(c.overall_acceptance())
                else "— (none proposed)",
                " / ".join(f"{v:.3f}" for v in last),
            ]
        )
    return [
        "## Counterfactual channels",
        "",
        "Forks given proposals per seed and round, the share of them with an accepted (verified) "
        "candidate over the whole run, and the counterfactual share of stored episodes at the end "
        "(per seed). Over training: `cf_channels.png` / `.pdf`.",
        "",
        md_table(
            [
                "env",
                "method",
                "proposed forks / round / seed",
                "acceptance (whole run)",
                "final CF buffer share",
            ],
            rows,
        ),
        "",
        "![counterfactual channels](cf_channels.png)",
        "",
    ]
