"""Success vs env steps and wall-clock for runs that differ only in ``num_envs``.

    python benchmarks/envcount_report.py runs/envcount/reach_n4 runs/envcount/reach_n16 ... \
        --out benchmarks/results/envcount_reach_cpu

Writes ``<out>.png`` (mean eval success ± SE vs env steps per seed, one line per env count) and
``<out>.md`` (first step at which every seed reached 0.95, final success, wall-clock, machine).
"""

from __future__ import annotations

import argparse
import json
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import numpy as np

from mjx_vcf.host.runlog import read_evals


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+")
    ap.add_argument("--out", required=True)
    ap.add_argument("--threshold", type=float, default=0.95)
    args = ap.parse_args()
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4), dpi=120)
    rows = []
    for run in args.runs:
        with open(os.path.join(run, "config.json")) as f:
            cfg = json.load(f)
        with open(os.path.join(run, "summary.json")) as f:
            summary = json.load(f)
        device = ""
        with open(os.path.join(run, "metrics.jsonl")) as f:
            for line in f:
                r = json.loads(line)
                if r.get("event") == "start":
                    device = f"{r.get('backend')} on {r.get('device')}"
                    break
        steps, succ, _ = read_evals(run)
        mean = succ.mean(axis=1)
        se = succ.std(axis=1, ddof=1) / np.sqrt(succ.shape[1])
        n = cfg["num_envs"]
        ax.plot(steps, mean, label=f"{n} envs/seed")
        ax.fill_between(steps, mean - se, mean + se, alpha=0.2)
        all_above = np.all(succ >= args.threshold, axis=1)
        first = int(steps[np.argmax(all_above)]) if all_above.any() else None
        rows.append((n, first, succ[-1].tolist(), summary["wall_s"], device))
    ax.set_xlabel("env steps per seed")
    ax.set_ylabel("eval success (mean ± SE over seeds)")
    ax.set_ylim(-0.02, 1.02)
    ax.grid(alpha=0.3)
    ax.legend()
    ax.set_title(f"{cfg['env']} / {cfg['method']}: env count at UTD {cfg['utd']}")
    fig.tight_layout()
    fig.savefig(args.out + ".png")
    with open(args.out + ".md", "w") as f:
        f.write(
            f"| envs per seed | first step with all seeds >= {args.threshold} | final success per seed | wall-clock (s) | backend/device |\n"
        )
        f.write("| --- | --- | --- | --- | --- |\n")
        for n, first, final, wall, device in rows:
            f.write(
                f"| {n} | {first if first is not None else 'never'} | {', '.join(f'{v:.2f}' for v in final)} | {wall:.0f} | {device} |\n"
            )
    with open(args.out + ".md") as f:
        print(f.read())


if __name__ == "__main__":
    main()
