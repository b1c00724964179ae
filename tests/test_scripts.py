"""The device-run shell scripts parse, and every ``gpu_session.sh`` part the docs tell people to run
exists (a GPU call is too scarce to spend on a typo)."""

from __future__ import annotations

import glob
import os
import re
import subprocess

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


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
    for doc in ("README.md", os.path.join("benchmarks", "README.md")):
        with open(os.path.join(ROOT, doc)) as f:
            for match in re.findall(r"gpu_session\.sh ([a-z0-9,]+)", f.read()):
                used.update(match.split(","))
    assert used, "the docs name no gpu_session.sh parts"
    assert used <= parts, f"documented but missing: {sorted(used - parts)}"
