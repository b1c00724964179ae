"""A grid report's figures: Figure 1 (final success per env and method, mean ± SE, seeds as dots,
horizon stamped under each bar) and the learning curves, as PNG and PDF; and the matplotlib
functions the other report figures share (pyplot, saving, titles). matplotlib is imported when a
figure is drawn.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from mjx_vcf.experiments.grid.spec import format_steps
from mjx_vcf.experiments.report.cell_results import CellResult, methods_in_order
from mjx_vcf.experiments.report.stats import se_over_seeds
from mjx_vcf.host.runlog import atomic_path


def pyplot() -> Any:
    """matplotlib.pyplot on the non-interactive Agg backend (imported on first use)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig: Any, stem: str) -> list[str]:
    """``stem``.png and ``stem``.pdf, each written atomically; returns both paths."""
    paths = [f"{stem}.png", f"{stem}.pdf"]
    with atomic_path(paths[0]) as tmp:
        fig.savefig(tmp, dpi=150)
    with atomic_path(paths[1]) as tmp:
        fig.savefig(tmp)
    return paths


def figure_title(grid: Mapping[str, Any], what: str) -> str:
    """A figure title: the grid name, what is shown, and the grid's note below."""
    return f"{grid['name']}: {what}" + (f"\n{grid['note']}" if grid.get("note") else "")


def paper_values(reference: Mapping[str, Any] | None) -> dict[tuple[str, str], tuple[float, int]]:
    """The paper's single-env success values by (env, method): (value, its horizon)."""
    out = {}
    for ref in (reference or {}).get("results", []):
        if ref.get("env") and not ref.get("envs"):
            out[(ref["env"], ref["method"])] = (float(ref["success"]), int(ref["horizon"]))
    return out


def plot_figure1(
    grid: Mapping[str, Any],
    results: Sequence[CellResult],
    stem: str,
    reference: Mapping[str, Any] | None = None,
) -> list[str]:
    """Grouped bars per env (methods as bars), mean ± SE, seeds as dots, horizon stamped under each
    bar; the paper's value for a cell (``reference``) as an open diamond beside its bar, with the
    paper's horizon written next to it."""
    plt = pyplot()
    paper = paper_values(reference)
    paper_labelled = False
    envs, labels = grid["envs"], methods_in_order(grid, results)
    colors = plt.get_cmap("tab10")
    width, gap = 0.8, 1.0
    fig_w = min(14.0, max(6.0, 1.5 + 0.45 * len(envs) * len(labels) + 0.6 * len(envs)))
    fig, ax = plt.subplots(figsize=(fig_w, 4.6))
    rng = np.random.default_rng(0)  # fixed jitter: regenerated figures are identical
    centers = []
    for e, env in enumerate(envs):
        x0 = e * (len(labels) * width + gap)
        centers.append(x0 + (len(labels) - 1) * width / 2)
        for m, label in enumerate(labels):
            x = x0 + m * width
            r = next((r for r in results if r.cell["env"] == env and r.label == label), None)
            color = colors(m % 10)
            if r is not None and r.done and r.stats is not None:
                s = r.stats
                ax.bar(
                    x,
                    s.mean,
                    width * 0.9,
                    color=color,
                    alpha=0.85,
                    label=label if e == 0 else None,
                    hatch="//" if r.cell.get("stand_in") else None,
                    edgecolor="white" if not r.cell.get("stand_in") else "k",
                )
                if not math.isnan(s.se):
                    ax.errorbar(x, s.mean, yerr=s.se, color="k", capsize=3, lw=1)
                jitter = rng.uniform(-0.18, 0.18, len(r.final)) * width
                ax.scatter(x + jitter, r.final, s=12, color="k", zorder=3, alpha=0.8)
            else:
                ax.bar(x, 0, width * 0.9, color=color, label=label if e == 0 else None)
                text = "not run" if r is None or r.status == "not-run-needs-VLM" else r.status
                ax.text(x, 0.02, text, rotation=90, ha="center", va="bottom", fontsize=7, color="grey")
            method = r.cell["method"] if r is not None else label
            if (env, method) in paper and not (r is not None and r.cell.get("stand_in")):
                value, horizon = paper[(env, method)]
                ax.scatter(
                    x + width * 0.3,
                    value,
                    marker="D",
                    s=28,
                    facecolors="none",
                    edgecolors="crimson",
                    linewidths=1.2,
                    zorder=4,
                    label=None if paper_labelled else "paper (its horizon)",
                )
                ax.annotate(
                    format_steps(horizon),
                    xy=(x + width * 0.3, value),
                    xytext=(4, 0),
                    textcoords="offset points",
                    fontsize=6,
                    color="crimson",
                    va="center",
                )
                paper_labelled = True
            stamp = r.horizon_stamp if r is not None else ""
            ax.annotate(
                stamp,
                xy=(x, 0),
                xycoords=("data", "axes fraction"),
                xytext=(0, -3),
                textcoords="offset points",
                ha="center",
                va="top",
                fontsize=7,
                style="italic",
                color="grey",
                rotation=90 if len(labels) > 4 else 0,
            )
    ax.set_xticks(centers, envs)
    ax.tick_params(axis="x", length=0, pad=30 if len(labels) > 4 else 14)
    ax.set_ylim(0, 1.16)  # headroom for the legend row above the 1.0 line
    ax.set_yticks(np.linspace(0, 1, 6))
    ax.set_ylabel("final eval success (mean ± SE)")
    n_seeds = len(grid["seeds"])
    eps = {r.cell.get("eval_episodes") for r in results}
    ax.set_title(
        figure_title(
            grid,
            f"final evaluation success ({n_seeds} seeds; dots: seeds; {'/'.join(map(str, eps))} "
            "episodes per seed)",
        ),
        fontsize=9,
    )
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=7, ncol=min(7, len(labels) + paper_labelled), loc="upper center", frameon=False)
    fig.tight_layout()
    paths = save_figure(fig, stem)
    plt.close(fig)
    return paths


def plot_learning_curves(grid: Mapping[str, Any], results: Sequence[CellResult], stem: str) -> list[str]:
    """Rows: envs; methods overlaid; mean over seeds with a ± SE band (partial runs dashed)."""
    plt = pyplot()
    envs, labels = grid["envs"], methods_in_order(grid, results)
    colors = plt.get_cmap("tab10")
    fig, axes = plt.subplots(len(envs), 1, figsize=(7, 2.6 * len(envs) + 0.6), squeeze=False, sharex=False)
    for e, env in enumerate(envs):
        ax = axes[e, 0]
        for m, label in enumerate(labels):
            r = next((r for r in results if r.cell["env"] == env and r.label == label), None)
            if r is None or not len(r.steps):
                continue
            mean, se = r.success.mean(axis=1), se_over_seeds(r.success)
            ls = "-" if r.done else "--"
            ax.plot(
                r.steps,
                mean,
                ls,
                color=colors(m % 10),
                lw=1.6,
                label=label + ("" if r.done else " (partial)"),
            )
            if not np.all(np.isnan(se)):
                ax.fill_between(r.steps, mean - se, mean + se, color=colors(m % 10), alpha=0.18, lw=0)
        ax.set_title(env, fontsize=9)
        ax.set_ylim(-0.02, 1.02)
        ax.set_ylabel("eval success")
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7, loc="upper left", frameon=False)
        else:
            ax.text(0.5, 0.5, "no runs", transform=ax.transAxes, ha="center", color="grey")
    axes[-1, 0].set_xlabel("env steps per seed")
    fig.suptitle(
        figure_title(grid, f"learning curves (mean ± SE over {len(grid['seeds'])} seeds)"), fontsize=9
    )
    fig.tight_layout()
    paths = save_figure(fig, stem)
    plt.close(fig)
    return paths
