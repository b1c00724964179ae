"""Shared pieces of the VLM-layer tests: a synthetic failed episode, a fake API key, and a local
mock transport serving the hand-written Messages API fixtures of ``tests/fixtures/vlm``."""

from __future__ import annotations

import functools
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import httpx2
import numpy as np
import pytest

from mjx_vcf.vlm.core.metrics import VLMMetrics
from mjx_vcf.vlm.core.types import EpisodeRecord
from mjx_vcf.vlm.providers.anthropic_backend import AnthropicBackend, AnthropicConfig
from mjx_vcf.vlm.providers.provider import QueryConfig, VLMProvider

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures" / "vlm"
API_KEY = "sk-ant-api03-TESTONLY-do-not-leak-0123456789abcdef"
DESIRED_GOAL = (1.234, 0.812, 0.610)


def load_fixture(name: str) -> dict[str, Any]:
    return json.loads((FIXTURES / "messages" / f"{name}.json").read_text())


def fixture_response(name: str) -> httpx2.Response:
    fx = load_fixture(name)
    return httpx2.Response(fx["status"], headers=fx["headers"], json=fx["body"])


@functools.cache
def synthetic_frames(T: int, size: int = 224) -> dict[int, np.ndarray]:
    """Distinct, cheap-to-encode RGB frames (not renders): one colour per step plus a marker."""
    frames = {}
    for t in range(T + 1):
        f = np.zeros((size, size, 3), np.uint8)
        f[...] = (t * 5 % 256, 40, 200 - t)
        f[10 + t : 20 + t, 10:30] = 255
        frames[t] = f
    return frames


def synthetic_record(
    task: str = "FetchPickAndPlace",
    episode_id: int = 7,
    slot: int = 3,
    desired_goal: tuple[float, float, float] = DESIRED_GOAL,
    with_frames: bool = True,
) -> EpisodeRecord:
    """A failed episode: the gripper descends, touches the cube at t~12, pushes it along -x until
    it loses contact at t=30, and the cube stops 0.2 m short of a goal in the air."""
    T = 50
    grip = np.zeros((T + 1, 3))
    obj = np.zeros((T + 1, 3))
    start_g, start_o = np.array([1.34, 0.75, 0.53]), np.array([1.40, 0.70, 0.425])
    for t in range(T + 1):
        if t <= 12:
            grip[t] = start_g + (np.array([1.43, 0.70, 0.43]) - start_g) * t / 12
            obj[t] = start_o
        elif t <= 30:
            grip[t] = grip[12] + np.array([-0.01, 0.003, 0.0]) * (t - 12)
            obj[t] = start_o + np.array([-0.01, 0.003, 0.0]) * (t - 12)
        else:
            grip[t] = grip[30] + np.array([0.0, 0.0, 0.01]) * (t - 30)
            obj[t] = obj[30]
    obs = np.zeros((T + 1, 25), np.float32)
    obs[:, 0:3], obs[:, 3:6], obs[:, 6:9] = grip, obj, obj - grip
    return EpisodeRecord(
        task=task,
        obs=obs,
        achieved_goal=obj,
        desired_goal=np.asarray(desired_goal),
        actions=np.zeros((T, 4)),
        episode_id=episode_id,
        slot=slot,
        frames=synthetic_frames(T) if with_frames else None,
    )


class MockAPI:
    """A local transport for the SDK: serves fixtures (or callables / exceptions) in order, the
    last one repeating, and keeps every request for inspection."""

    def __init__(self, *responses: str | Callable[[httpx2.Request], httpx2.Response] | Exception) -> None:
        self.queue = list(responses)
        self.requests: list[httpx2.Request] = []

    def handler(self, request: httpx2.Request) -> httpx2.Response:
        self.requests.append(request)
        item = self.queue.pop(0) if len(self.queue) > 1 else self.queue[0]
        if isinstance(item, Exception):
            raise type(item)(str(item), request=request)
        if callable(item):
            return item(request)
        return fixture_response(item)

    def client(self) -> httpx2.Client:
        return httpx2.Client(transport=httpx2.MockTransport(self.handler))

    def bodies(self) -> list[dict[str, Any]]:
        return [json.loads(r.content) for r in self.requests if r.content]


@pytest.fixture
def api_key(monkeypatch: pytest.MonkeyPatch) -> str:
    monkeypatch.setenv("ANTHROPIC_API_KEY", API_KEY)
    return API_KEY


def anthropic_provider(
    mock: MockAPI,
    query: QueryConfig = QueryConfig(),
    metrics: VLMMetrics | None = None,
    env_for: dict[str, Any] | None = None,
    **config: Any,
) -> VLMProvider:
    config.setdefault("max_retries", 2)
    backend = AnthropicBackend(AnthropicConfig(**config), http_client=mock.client())
    return VLMProvider(backend, query, metrics=metrics, env_for=env_for or {})
