"""The persistent compilation cache a training run turns on (mjx_vcf.host.compile_cache)."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

from mjx_vcf.host import compile_cache


def test_choose_order(monkeypatch, tmp_path):
    monkeypatch.delenv(compile_cache.ENV_VAR, raising=False)
    monkeypatch.delenv("JAX_COMPILATION_CACHE_DIR", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert compile_cache.choose(None) == os.path.join(str(tmp_path), "mjx-vcf", "xla")
    monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", "/jax/dir")
    assert compile_cache.choose(None) == "/jax/dir"
    monkeypatch.setenv(compile_cache.ENV_VAR, "/ours")
    assert compile_cache.choose(None) == "/ours"
    assert compile_cache.choose("/flag") == "/flag"
    for off in ("none", "NONE", "off", " "):
        assert compile_cache.choose(off) is None
    monkeypatch.setenv(compile_cache.ENV_VAR, "none")
    assert compile_cache.choose(None) is None


_CHILD = textwrap.dedent(
    """
    import sys
    import jax, jax.numpy as jnp
    from jax import monitoring
    from mjx_vcf.host import compile_cache
    hits = []
    monitoring.register_event_listener(lambda name, **kw: hits.append(name))
    print("dir", compile_cache.enable(sys.argv[1]))
    jax.jit(lambda x: jnp.sin(x) @ jnp.cos(x).T + 1.0)(jnp.ones((64, 64))).block_until_ready()
    print("hit", "/jax/compilation_cache/cache_hits" in hits)
    """
)


def _child(arg: str, env_extra: dict[str, str]) -> list[str]:
    env = {
        **os.environ,
        "JAX_PLATFORMS": "cpu",
        "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0",
        **env_extra,
    }
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    out = subprocess.run(
        [sys.executable, "-c", _CHILD, arg], capture_output=True, text=True, env=env, timeout=120, check=True
    )
    return out.stdout.split("\n")


def test_a_second_process_loads_what_the_first_compiled(tmp_path):
    cache = str(tmp_path / "cache")
    first = _child(cache, {})
    assert first[:2] == [f"dir {cache}", "hit False"]
    assert any(files for _, _, files in os.walk(cache)), "the first process wrote its program"
    second = _child(cache, {})
    assert second[:2] == [f"dir {cache}", "hit True"]
    off = _child("none", {})
    assert off[:2] == ["dir None", "hit False"]


def test_uncreatable_directory_warns_and_runs_uncached(tmp_path, capsys):
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    import jax

    before = (jax.config.jax_compilation_cache_dir, jax.config.jax_enable_compilation_cache)
    try:
        assert compile_cache.enable(str(blocker / "cache")) is None
    finally:
        jax.config.update("jax_compilation_cache_dir", before[0])
        jax.config.update("jax_enable_compilation_cache", before[1])
    assert "no compilation cache" in capsys.readouterr().err


def test_a_configured_cache_is_kept():
    import jax

    current = jax.config.jax_compilation_cache_dir
    assert current, "conftest configures the test session's cache"
    assert compile_cache.enable(None) == current
