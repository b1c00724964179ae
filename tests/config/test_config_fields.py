"""Field roles live on TrainConfig's fields (mjx_vcf.config.fields): the lists the program cache,
the packer, ``--resume`` and the grid hash read are derived from them, and a config's identity
(its config.json and grid hash) is what it was before the roles moved onto the fields."""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path

import pytest

from mjx_vcf.config import fields
from mjx_vcf.config.train import METHODS, SACConfig, TrainConfig

ROOT = Path(__file__).resolve().parents[2]

# The four lists as they were written out by hand in four modules, before they became roles.
HAND_WRITTEN = {
    "host_only": {
        "out_dir",
        "total_steps",
        "eval_every",
        "eval_episodes",
        "checkpoint_every",
        "keep_checkpoints",
        "progress",
        "tensorboard",
    },
    "per_group": {
        "method",
        "replay_capacity",
        "seeds",
        "normalize_obs",
        "norm_clip",
        "obs_clip",
        "sac",
        "her",
        "sampler",
        "localizer",
        "cf",
        "vlm",
        "out_dir",
        "tensorboard",
        "progress",
    },
    "learner_shape": {"replay_capacity"},  # and, in SACConfig, hidden and batch_size
    "resume_may_change": {"total_steps", "progress", "tensorboard", "keep_checkpoints", "threads", "devices"},
    "unhashed": {"out_dir", "progress", "tensorboard", "keep_checkpoints", "devices", "threads"},
}


def test_each_role_lists_the_fields_the_hand_written_list_held():
    assert set(fields.ROLES) == set(HAND_WRITTEN)
    for role, names in HAND_WRITTEN.items():
        assert set(fields.fields_with_role(TrainConfig, role)) == names, role


def test_the_modules_read_their_lists_from_the_roles():
    from mjx_vcf.cli import RESUME_MAY_CHANGE
    from mjx_vcf.experiments.grid.layout import UNHASHED
    from mjx_vcf.program.packing import PER_GROUP_FIELDS, SHAPE_FIELDS
    from mjx_vcf.program.program import HOST_ONLY_FIELDS

    assert set(HOST_ONLY_FIELDS) == HAND_WRITTEN["host_only"]
    assert set(PER_GROUP_FIELDS) == HAND_WRITTEN["per_group"]
    assert SHAPE_FIELDS == ("replay_capacity", "sac.hidden", "sac.batch_size")
    assert set(RESUME_MAY_CHANGE) == HAND_WRITTEN["resume_may_change"]
    assert set(UNHASHED) == HAND_WRITTEN["unhashed"]


def test_roles_are_checked_when_the_config_class_is_defined():
    with pytest.raises(TypeError, match="unknown field role"):
        fields.field(1, host_olny=True)
    with pytest.raises(KeyError, match="unknown field role 'hostonly'"):
        fields.fields_with_role(TrainConfig, "hostonly")


def test_a_new_role_is_one_entry_and_one_keyword(monkeypatch):
    """What adding a role takes: an entry of ROLES, then the keyword on the fields that have it."""
    monkeypatch.setitem(fields.ROLES, "shape", "changes the compiled graph's shapes")

    @dataclasses.dataclass(frozen=True)
    class Toy:
        width: int = fields.field(256, shape=True)
        lr: float = fields.field(3e-4, per_group=True)
        plain: int = 0

    assert fields.fields_with_role(Toy, "shape") == ("width",)
    assert fields.fields_with_role(Toy, "per_group") == ("lr",)
    assert fields.fields_with_role(Toy(), "unhashed") == ()


def test_roles_metadata_leaves_the_config_as_it_was():
    """Field metadata is no part of equality, asdict or the JSON: a config built from today's
    defaults serialises to the bytes and grid hash it had before (pinned per method)."""
    from mjx_vcf.experiments.grid.layout import config_hash

    pinned = {  # (grid config hash, sha256 of to_json()[:16]) of TrainConfig.for_method(m) on main
        "uniform": ("dc2feea88db2390b", "da465b33323558d0"),
        "her": ("335b3f2b228c94b8", "ce30436be5933646"),
        "per": ("dd25ce2169062f2a", "58c96ff492534dfd"),
        "semantic-per": ("e54b4870420cded8", "47dce2d25e128ec3"),
        "vlm-rb": ("cfcc64fb5b7ea379", "8f92117190915588"),
        "oracle-cf": ("e47ce837646b713e", "20d2cb9166afe28f"),
        "verified-cf": ("684af80f6d111ba3", "00024ba3e346a477"),
    }
    for method, (grid_hash, json_hash) in pinned.items():
        config = TrainConfig.for_method(method)
        assert config_hash(config.to_dict()) == grid_hash, method
        assert hashlib.sha256(config.to_json().encode()).hexdigest()[:16] == json_hash, method
    assert set(pinned) <= set(METHODS)


def _committed_cells() -> list[tuple[Path, str]]:
    """(config.json, the hash its grid.json recorded) of every committed grid cell in results/."""
    out = []
    for grid in sorted(ROOT.glob("results/*/grid.json")):
        for cell in json.loads(grid.read_text())["cells"]:
            path = grid.parent / cell["dir"] / "config.json"
            if path.exists():
                out.append((path, cell["config_hash"]))
    return out


def test_committed_grid_cells_keep_their_hash():
    from mjx_vcf.experiments.grid.layout import config_hash

    cells = _committed_cells()
    assert len(cells) >= 10, "results/ holds committed grids"
    for path, recorded in cells:
        saved = json.loads(path.read_text())
        assert config_hash(saved) == recorded, path
        assert config_hash(TrainConfig.from_dict(saved).to_dict()) == recorded, path


def _config_classes(cls: type) -> list[type]:
    """``cls`` and every config dataclass nested in it, depth first."""
    out = [cls]
    for f in dataclasses.fields(cls):
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        if dataclasses.is_dataclass(default):
            out += _config_classes(type(default))
    return out


def test_every_field_has_a_docstring():
    """The CLI's help is made of the field docstrings: a field without one would be a bare flag."""
    classes = _config_classes(TrainConfig)
    assert len(classes) == 7  # TrainConfig, SAC, HER, sampler, CF, verifier, VLM
    for cls in classes:
        docs = fields.field_docs(cls)
        missing = [f.name for f in dataclasses.fields(cls) if not docs.get(f.name)]
        assert missing == [], f"{cls.__name__}: {missing}"
    assert fields.field_docs(SACConfig)["gamma"] == "Discount (Fetch-standard)."
    # Folded to one line: the docstring of total_steps spans five source lines.
    assert "\n" not in fields.field_docs(TrainConfig)["total_steps"]


def test_a_resume_may_change_the_unhashed_fields_and_the_horizon():
    """What --resume accepts and what a grid cell's hash ignores are one judgement (a field that
    does not change what a run computes), apart from the run directory (a resume stays in its
    own) and the horizon (a resume may extend it; a longer cell is another cell)."""
    resume = set(fields.fields_with_role(TrainConfig, "resume_may_change"))
    unhashed = set(fields.fields_with_role(TrainConfig, "unhashed"))
    assert resume == (unhashed - {"out_dir"}) | {"total_steps"}
    host_only = set(fields.fields_with_role(TrainConfig, "host_only"))
    assert unhashed - {"devices", "threads"} <= host_only  # placement changes the program, not the numbers
