"""What ``mjx-vcf grid --launcher ray`` is asked to do (the cluster address, GPUs per unit, the
storage mode, the scratch path, retries), checked before anything starts.

Neither Ray nor JAX is imported here: the CLI builds and validates these settings, and a user who
never installed Ray gets one clear line instead of an ImportError from deep inside the runner.
:mod:`mjx_vcf.experiments.grid.ray_pool` runs the grid with them.
"""

from __future__ import annotations

import dataclasses
import importlib.util

from mjx_vcf.errors import UserError

LAUNCHERS = ("local", "ray")
STORAGE_MODES = ("auto", "shared", "copy")
"""auto: a task writes into the results folder where its node sees it (shared storage) and returns
its files otherwise; shared: every node must see it; copy: every task returns its files."""


@dataclasses.dataclass(frozen=True)
class RaySettings:
    """How the grid's units are spread over a Ray cluster."""

    address: str | None = None
    """``auto``, ``HOST:PORT`` or a ``ray://`` client address; None starts a Ray instance on this
    machine for the grid's lifetime."""
    gpus_per_unit: float | None = None
    """GPUs each unit (cell or pack) asks for; None: 1 on a cluster with GPUs, 0 on one without.
    Fractions let small units share a card; more than 1 gives a unit several GPUs of one node."""
    storage: str = "auto"
    scratch: str | None = None
    """Node-local folder for the runs of units whose node does not see the results folder (their
    checkpoints stay there while they train); None: ``<tmp>/mjx-vcf-grid`` on each node."""
    retries: int = 3
    """How often a unit is started again after its node or worker died under it."""


def check_settings(settings: RaySettings) -> None:
    """Every problem of the settings in one UserError."""
    problems = []
    if settings.storage not in STORAGE_MODES:
        problems.append(f"--storage must be one of {', '.join(STORAGE_MODES)}, got {settings.storage!r}")
    gpus = settings.gpus_per_unit
    if gpus is not None and (gpus < 0 or (gpus > 1 and gpus != int(gpus))):
        problems.append(
            f"--gpus-per-unit must be a fraction of one GPU or a whole number of GPUs, got {gpus}"
        )
    if settings.retries < 0:
        problems.append(f"--retries must be >= 0, got {settings.retries}")
    if problems:
        raise UserError("; ".join(problems))


def require_ray() -> None:
    """Fail in one line when Ray is not installed (it is an optional extra)."""
    if importlib.util.find_spec("ray") is None:
        raise UserError(
            "--launcher ray needs Ray, which is not installed: pip install 'mjx-vcf[ray]' "
            "(or use the default --launcher local)"
        )
