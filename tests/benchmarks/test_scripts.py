"""The device-run shell scripts parse, and every ``gpu_session.sh`` part the docs tell people to run
exists (GPU time is too scarce to spend on a typo)."""

from __future__ import annotations

import glob
import os
import re
import subprocess

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def test_shell_scripts_parse():
    scripts = [*sorted(glob.glob(os.path.join(ROOT, "benchmarks", "*.sh"))), os.path.join(ROOT, ".ci", "run")]
    assert len(scripts) >= 3
    for path in scripts:
        out = subprocess.run(["bash", "-n", path], capture_output=True, text=True)
        assert out.returncode == 0, f"{path}: {out.stderr}"


def test_documented_gpu_session_parts_exist():
    with open(os.path.join(ROOT, "benchmarks", "gpu_session.sh")) as f:
        parts = set(re.findall(r"^\s{4}([a-z0-9]+)\)", f.read(), flags=re.M))
    assert {"push", "verifier", "replay", "grid", "sweep"} <= parts
    used = set()
    for doc in ("README.md", os.path.join("docs", "results.md"), os.path.join("benchmarks", "README.md")):
        with open(os.path.join(ROOT, doc)) as f:
            for match in re.findall(r"gpu_session\.sh ([a-z0-9,]+)", f.read()):
                used.update(match.split(","))
    assert used, "the docs name no gpu_session.sh parts"
    assert used <= parts, f"documented but missing: {sorted(used - parts)}"


def test_documented_fig1_units_name_runnable_cells():
    """Every FIG1_ONLY unit in the docs selects cells of experiments/fig1_500k.yaml that need no VLM,
    and the units together cover all of them (none is left out of the plan, none runs twice)."""
    from mjx_vcf.experiments.grid import cells, spec

    plan = cells.plan(spec.load_spec(os.path.join(ROOT, "experiments", "fig1_500k.yaml")))
    runnable = {(c.env, c.method) for c in plan if c.runnable}
    assert len(runnable) == 24
    texts = []
    for path in (os.path.join("benchmarks", "README.md"), os.path.join("experiments", "fig1_500k.yaml")):
        with open(os.path.join(ROOT, path)) as f:
            texts.append(f.read())
    units = re.findall(r"FIG1_ONLY=(\S+)", texts[0])
    assert len(units) >= 3
    for unit in units:
        pairs = dict(kv.split("=", 1) for kv in unit.split(",") if kv.startswith("env="))
        methods = [kv.split("=", 1)[1] for kv in unit.split(",") if kv.startswith("method=")]
        assert len(pairs) == 1 and methods, unit
        assert {(pairs["env"], m) for m in methods} <= runnable, unit
    # The spec's own order: one unit (one pack) per env, together naming every runnable cell once.
    listed = re.findall(r"\d+\. env=(\w+),((?:method=[\w+-]+,?)+)", texts[1])
    named = [(env, m.split("=", 1)[1]) for env, ms in listed for m in ms.rstrip(",").split(",")]
    assert len(named) == len(set(named)) and set(named) == runnable
