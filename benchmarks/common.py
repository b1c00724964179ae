"""Shared benchmark helpers: machine description, timing, result files."""

from __future__ import annotations

import json
import os
import platform
import subprocess
import time
from collections.abc import Callable
from typing import Any

import jax


def machine() -> dict[str, Any]:
    dev = jax.devices()[0]
    info: dict[str, Any] = {
        "jax": jax.__version__,
        "backend": jax.default_backend(),
        "device": getattr(dev, "device_kind", str(dev)),
        "device_count": jax.device_count(),
        "cpu": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "python": platform.python_version(),
    }
    try:
        import mujoco

        info["mujoco"] = mujoco.__version__
    except ImportError:
        pass
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    info["cpu"] = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    if info["backend"] == "gpu":
        try:
            info["nvidia_smi"] = subprocess.run(
                ["nvidia-smi", "--query-gpu=name,memory.total,driver_version", "--format=csv,noheader"],
                capture_output=True,
                text=True,
                timeout=20,
            ).stdout.strip()
        except (OSError, subprocess.SubprocessError):
            pass
    return info


def machine_tag(info: dict[str, Any] | None = None) -> str:
    info = info or machine()
    name = info["device"] if info["backend"] != "cpu" else "cpu"
    return "".join(ch if ch.isalnum() else "_" for ch in name).strip("_").lower()


def block(tree: Any) -> Any:
    return jax.block_until_ready(tree)


def timed(fn: Callable[[], Any], repeats: int = 5) -> tuple[float, list[float]]:
    """Median wall time of ``fn`` (which must block on its result) over ``repeats`` calls."""
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    times_sorted = sorted(times)
    return times_sorted[len(times) // 2], times


def write_result(out_dir: str, name: str, payload: dict[str, Any]) -> str:
    os.makedirs(out_dir, exist_ok=True)
    info = payload.setdefault("machine", machine())
    path = os.path.join(out_dir, f"{name}_{machine_tag(info)}.json")
    with open(path, "w") as f:
        json.dump(payload, f, indent=2)
    print(f"[bench] wrote {path}", flush=True)
    return path
