"""A rejected key or an unknown model is fatal, one line, before any training;
other VLM failures stay counted fallbacks, summarised at the end of the run.

The real anthropic SDK talks to a stdlib HTTP server on 127.0.0.1 (real sockets) that answers
every request with one status and Anthropic's error body.
"""

from __future__ import annotations

import http.server
import json
import threading
from collections.abc import Iterator
from pathlib import Path

import pytest

from mjx_vcf.config.train import TrainConfig
from mjx_vcf.errors import PREFIX, UserError
from tests.host.test_vlm_channel import _as_overrides
from tests.runs import tiny_config

KEY = "sk-ant-api03-AUTH-SENTINEL-0f1e2d3c4b5a69788796a5b4c3d2e1f0"

ERRORS = {
    400: ("invalid_request_error", "messages: bad request"),
    401: ("authentication_error", "invalid x-api-key"),
    403: ("permission_error", "Your API key does not have permission to use the specified resource."),
    404: ("not_found_error", "model: claude-opus-4-7"),
    500: ("api_error", "Internal server error"),
}


class ErrorServer:
    """Answers POST (messages) with ``post``, GET (models) with ``get`` (None: no GET handler,
    the stdlib's 501, as a proxy without the models API would)."""

    def __init__(self, post: int, get: int | None) -> None:
        self.post = post
        self.requests: list[str] = []
        self.keys: list[str] = []
        outer = self

        class Handler(http.server.BaseHTTPRequestHandler):
            def _answer(self, code: int) -> None:
                outer.requests.append(f"{self.command} {self.path}")
                outer.keys.append(
                    self.headers.get("x-api-key")
                    or self.headers.get("authorization", "").removeprefix("Bearer ")
                )
                n = int(self.headers.get("content-length") or 0)
                self.rfile.read(n)
                kind, message = ERRORS[code]
                body = json.dumps({"type": "error", "error": {"type": kind, "message": message}}).encode()
                self.send_response(code)
                self.send_header("content-type", "application/json")
                self.send_header("content-length", str(len(body)))
                self.end_headers()
                self.wfile.write(body)

            def do_POST(self) -> None:
                self._answer(post)

            if get is not None:

                def do_GET(self) -> None:
                    self._answer(get)

            def log_message(self, *args: object) -> None:
                pass

        self.server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.server.server_address[1]}"
        threading.Thread(target=self.server.serve_forever, daemon=True).start()

    def close(self) -> None:
        self.server.shutdown()
        self.server.server_close()


@pytest.fixture
def server(request: pytest.FixtureRequest) -> Iterator[ErrorServer]:
    post, get = request.param
    s = ErrorServer(post, get)
    yield s
    s.close()


@pytest.fixture
def key(monkeypatch: pytest.MonkeyPatch) -> str:
    monkeypatch.setenv("ANTHROPIC_API_KEY", KEY)
    return KEY


def _one_error_line(err: str) -> str:
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith(PREFIX), err
    return lines[0]


def _tree_text(root: Path) -> str:
    return "".join(p.read_text(errors="replace") for p in root.rglob("*") if p.is_file())


FATAL = {"401": (401, 401), "403": (403, 403), "404 not_found_error": (404, 404)}


@pytest.mark.parametrize("server", list(FATAL.values()), ids=list(FATAL), indirect=True)
def test_probe_refuses_a_rejected_key_or_unknown_model(server, key, tmp_path, capsys) -> None:
    from mjx_vcf.cli import main

    out = tmp_path / "probe"
    argv = ["vlm", "probe", "--provider", "anthropic", "--base-url", server.url, "--episodes", "2"]
    rc = main([*argv, "--out", str(out)])
    cap = capsys.readouterr()
    line = _one_error_line(cap.err)
    assert rc == 2 and cap.out == ""
    expected = "has no model 'claude-opus-4-7'" if server.post == 404 else "refused the credentials"
    assert expected in line and ERRORS[server.post][0] in line, line
    assert server.requests == ["GET /v1/models/claude-opus-4-7"]  # the preflight, nothing else
    assert server.keys == [KEY] and KEY not in cap.err
    assert not out.exists() or not any(out.iterdir())  # no episode rendered, nothing written


@pytest.mark.parametrize("server", [(401, None)], ids=["messages 401, no models API"], indirect=True)
def test_probe_stops_at_the_first_fatal_answer(server, key, tmp_path, capsys) -> None:
    """A server the preflight cannot check (GET unsupported): the first 401 answer stops it."""
    from mjx_vcf.cli import main

    out = tmp_path / "probe"
    argv = ["vlm", "probe", "--provider", "anthropic", "--base-url", server.url, "--episodes", "2"]
    rc = main([*argv, "--out", str(out)])
    cap = capsys.readouterr()
    line = _one_error_line(cap.err)
    assert rc == 2 and "refused the credentials" in line and KEY not in line
    assert server.requests == ["POST /v1/messages"]  # (the unhandled GET is not logged) then it stops
    assert KEY not in _tree_text(tmp_path)


def _vlm_config(run_dir: Path, url: str, total_steps: int = 300) -> TrainConfig:
    # The call gate waits for 20 finished episodes (GateConfig.min_episodes): 1000 env steps here.
    base = tiny_config(
        str(run_dir),
        env="FetchReach",
        seeds=(1,),
        total_steps=total_steps,
        eval_every=total_steps // 2,
        eval_episodes=2,
    )
    overrides = {
        "vlm.provider": "anthropic",
        "vlm.base_url": url,
        "vlm.min_success": 0.0,
        "vlm.max_retries": 0,
        "vlm.timeout_s": 5.0,
        "cf.forks_per_round": 2,
    }
    return TrainConfig.for_method("vlm-cf", **{**_as_overrides(base), **overrides})


@pytest.mark.parametrize("server", [(401, 401)], ids=["401"], indirect=True)
def test_train_refuses_a_rejected_key_before_training(server, key, tmp_path, capsys) -> None:
    from mjx_vcf.host.trainer import Trainer

    run_dir = tmp_path / "run"
    with pytest.raises(UserError, match="refused the credentials"):
        Trainer(_vlm_config(run_dir, server.url)).run()
    assert server.requests == ["GET /v1/models/claude-opus-4-7"]
    assert not run_dir.exists()  # refused before the run directory is touched: rerunning just works


@pytest.mark.parametrize("server", [(500, None)], ids=["5xx"], indirect=True)
def test_failed_calls_are_summarised_loudly(server, key, tmp_path, capsys) -> None:
    """5xx: no fatal error, training completes; one stderr line names the failures by kind, and
    summary.json says the channel got no answer. The key is in no file."""
    from mjx_vcf.host.trainer import Trainer

    run_dir = tmp_path / "run"
    summary = Trainer(_vlm_config(run_dir, server.url, total_steps=1400)).run()
    err = capsys.readouterr().err
    warnings = [line for line in err.splitlines() if "VLM channel" in line]
    assert len(warnings) == 1 and warnings[0].startswith("[train] warning: "), err
    assert "no VLM answer at all" in warnings[0] and "server_error" in warnings[0]
    vlm = json.loads((run_dir / "summary.json").read_text())["vlm"]
    assert vlm == summary["vlm"]
    assert vlm["no_answer"] and vlm["parsed"] == 0 and vlm["calls"] > 0
    assert vlm["failures"] == {"server_error": vlm["calls"]}
    assert any(r.startswith("POST") for r in server.requests)
    assert KEY not in _tree_text(tmp_path) and KEY not in err
