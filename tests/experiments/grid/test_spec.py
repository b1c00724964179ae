"""Planning a grid without running it: VLM cells need a usable provider, stand-in providers are
labelled as such, every spec error is one clear message, and shards split cells evenly."""

from __future__ import annotations

import pytest

from mjx_vcf.cli import main
from mjx_vcf.config.train import ConfigError
from mjx_vcf.experiments.grid import cells as cells_mod
from mjx_vcf.experiments.grid import layout as layout_mod
from mjx_vcf.experiments.grid import spec as spec_mod
from tests.runs import TINY_GRID
from tests.runs import write_grid_spec as _write_spec

TINY = {**TINY_GRID, "envs": ["FetchReach"]}
"""The tiny grid on a Fetch task (planning only: nothing here trains)."""


# -- planning: VLM cells, specs, shards -----------------------------------------------------------------


def _plan(**changes):
    # Four envs per seed: the counterfactual channel forks up to 4 of them per round.
    spec = spec_mod.spec_from_dict(
        {**TINY, "num_envs": 4, "methods": ["her", "verified-cf", "vlm-cf"], **changes}
    )
    return {c.method: c for c in cells_mod.plan(spec)}


def test_vlm_cells_need_a_usable_provider(monkeypatch):
    monkeypatch.delenv("ANTHROPIC_API_KEY", raising=False)
    cells = _plan()
    assert cells["her"].runnable and not cells["her"].needs_vlm
    assert cells["verified-cf"].reason.startswith(layout_mod.NOT_RUN_VLM) and cells["vlm-cf"].needs_vlm
    cells = _plan(vlm={"provider": "anthropic"})
    assert "ANTHROPIC_API_KEY is not set" in cells["verified-cf"].reason
    monkeypatch.setenv("ANTHROPIC_API_KEY", "sk-test-not-used")
    cells = _plan(vlm={"provider": "anthropic", "model": "claude-opus-4-7"})
    assert cells["verified-cf"].runnable and cells["verified-cf"].label == "verified-cf [provider=anthropic]"
    assert not cells["verified-cf"].stand_in and cells["verified-cf"].dir.endswith("verified-cf@anthropic")
    # The provider is applied to VLM cells only: a baseline's config (and hash) does not change.
    assert cells["her"].config_hash == _plan()["her"].config_hash
    assert "vlm.base_url" in _plan(vlm={"provider": "openai-compatible"})["vlm-cf"].reason


def test_stand_in_providers_are_labelled_never_as_a_vlm():
    cells = _plan(method_overrides={"vlm-cf": {"vlm.provider": "geometric"}})
    assert cells["vlm-cf"].runnable and cells["vlm-cf"].stand_in
    assert cells["vlm-cf"].label == "vlm-cf [provider=geometric]"
    assert not cells["verified-cf"].runnable  # the override was for vlm-cf alone


def test_grid_spec_errors_are_clear(tmp_path, capsys):
    with pytest.raises(ConfigError, match="unknown grid key"):
        spec_mod.spec_from_dict({**TINY, "metods": ["her"]})
    with pytest.raises(ConfigError, match="unknown nope"):
        spec_mod.spec_from_dict({**TINY, "methods": ["nope"]})
    with pytest.raises(ConfigError, match="not in this grid's methods"):
        spec_mod.spec_from_dict({**TINY, "horizons": {"uniform": "1M"}})
    with pytest.raises(ConfigError, match="grid's own keys"):
        spec_mod.spec_from_dict({**TINY, "overrides": {"total_steps": 5}})
    with pytest.raises(ConfigError, match="sac.gama"):
        cells_mod.plan(spec_mod.spec_from_dict({**TINY, "overrides": {"sac.gama": 0.9}}))
    # Every problem of a spec in one error, as the trainer's config reports them.
    with pytest.raises(ConfigError) as many:
        spec_mod.spec_from_dict(
            {**TINY, "metods": 1, "envs": ["FetchFoo"], "seeds": [1.5], "total_steps": "lots"}
        )
    for part in (
        "unknown grid key(s) metods",
        "envs: unknown FetchFoo",
        "seeds: expected",
        "total_steps: expected",
    ):
        assert part in str(many.value), part
    spec = spec_mod.spec_from_dict(
        {
            **TINY,
            "methods": ["her", "per"],
            "horizons": {"her": "250k", "per": {"default": "3M", "FetchReach": 1_000}},
        }
    )
    assert (spec.horizon("her", "FetchReach"), spec.horizon("per", "FetchReach")) == (250_000, 1_000)
    assert [spec_mod.format_steps(s) for s in (250_000, 3_000_000, 1_600, 400)] == [
        "250k",
        "3M",
        "1.6k",
        "400",
    ]
    assert main(["grid", str(tmp_path / "missing.yaml")]) == 2
    assert main(["grid", _write_spec(tmp_path / "s.yaml"), "--only", "method=nope", "--dry-run"]) == 2
    err = capsys.readouterr().err
    assert "no such grid spec" in err and "--only method=nope: not in this grid" in err


def test_shards_split_cells_evenly_by_horizon():
    spec = spec_mod.spec_from_dict(
        {
            **TINY,
            "methods": ["her", "per", "uniform", "verified-cf"],
            "envs": ["FetchReach", "FetchPush"],
            "horizons": {"uniform": 1200},
        }
    )
    cells = cells_mod.plan(spec)
    shards = [cells_mod.shard(cells, i, 2) for i in range(2)]
    runnable = [[c.index for c in s if c.runnable] for s in shards]
    assert sorted(runnable[0] + runnable[1]) == [c.index for c in cells if c.runnable]
    assert not set(runnable[0]) & set(runnable[1])
    loads = [sum(cells[i].horizon for i in r) for r in runnable]
    assert loads == [2000, 2000]  # 1200 + 400 + 400 on each
