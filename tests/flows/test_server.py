"""The kept loopback Prefect server: `consistentex server start|stop|status` and its pick-up by runs."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import urllib.request

import pytest
from typer.testing import CliRunner

from consistentex.flows import server
from consistentex.flows.cli import app


@pytest.fixture
def private_cache(tmp_path, monkeypatch):
    """Everything under tmp_path: the state file, the server's home; no API configured."""
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    monkeypatch.delenv("CONSISTENTEX_SERVER_STATE", raising=False)
    monkeypatch.delenv("PREFECT_API_URL", raising=False)
    monkeypatch.delenv("PREFECT_API_SSL_CERT_FILE", raising=False)
    return tmp_path / "cache" / "consistentex"


def _dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def test_no_server_changes_nothing(private_cache):
    assert server.state_path() == private_cache / "server.json"
    r = CliRunner().invoke(app, ["server", "status"])
    assert r.exit_code == 1 and "no kept server" in r.output
    assert server.use_kept_server() is None and "PREFECT_API_URL" not in os.environ
    r = CliRunner().invoke(app, ["server", "stop"])
    assert r.exit_code == 0 and "no kept server was running" in r.output


def test_stale_state_is_ignored_and_cleared(private_cache):
    private_cache.mkdir(parents=True)
    state = server.ServerState(url="http://127.0.0.1:9/api", pid=_dead_pid(), port=9, home=str(private_cache),
                               log="x.log", ca_file=None, prefect_version="0", started=0.0)
    (private_cache / "server.json").write_text(json.dumps(state.__dict__))
    st = server.server_status()
    assert st.state == state and not st.running and not st.healthy
    assert "stale" in server.describe(st)
    assert server.use_kept_server() is None and "PREFECT_API_URL" not in os.environ
    assert server.stop_server() is None and not (private_cache / "server.json").exists()


def test_an_api_url_already_set_wins(private_cache, monkeypatch):
    monkeypatch.setenv("PREFECT_API_URL", "http://127.0.0.1:1/api")
    assert server.use_kept_server() is None and os.environ["PREFECT_API_URL"] == "http://127.0.0.1:1/api"


def test_a_live_process_that_is_not_a_prefect_server_is_never_signalled(private_cache):
    private_cache.mkdir(parents=True)
    state = server.ServerState(url="http://127.0.0.1:9/api", pid=os.getpid(), port=9, home=str(private_cache),
                               log="x.log", ca_file=None, prefect_version="0", started=0.0)
    (private_cache / "server.json").write_text(json.dumps(state.__dict__))
    assert not server.server_status().running  # pytest's pid: alive, but no `prefect server start`
    assert server.stop_server() is None  # removed the state, signalled nothing (we are still here)


@pytest.mark.slow
def test_start_status_pickup_stop(private_cache, monkeypatch):
    r = CliRunner().invoke(app, ["server", "start"])
    assert r.exit_code == 0 and "started at http://127.0.0.1:" in r.output, r.output
    try:
        st = server.read_state()
        assert st.url.startswith("http://127.0.0.1:") and st.url.endswith("/api") and st.home.startswith(str(private_cache))
        with urllib.request.urlopen(f"{st.url}/health", timeout=5) as resp:
            assert resp.status == 200
        r = CliRunner().invoke(app, ["server", "status"])
        assert r.exit_code == 0 and f"running at {st.url}" in r.output
        again, started = server.start_server()
        assert not started and again.pid == st.pid  # one kept server, not two
        # a run's environment picks it up (what the CLI does before a flow)
        assert server.use_kept_server() == st.url
        assert os.environ["PREFECT_API_URL"] == st.url and os.path.isfile(os.environ["PREFECT_API_SSL_CERT_FILE"])
        # pop, not monkeypatch.delenv: delenv would record the kept server's URL and put it back
        # into os.environ at teardown, pointing every later test's subprocesses at a dead server
        os.environ.pop("PREFECT_API_URL")
        os.environ.pop("PREFECT_API_SSL_CERT_FILE")
        assert server.server_users() == []  # this process is the user: not counted against itself
        server.release_user()
    finally:
        r = CliRunner().invoke(app, ["server", "stop"])
    assert r.exit_code == 0 and f"stopped the Prefect server at {st.url} (pid {st.pid})" in r.output
    assert not server.healthy(st.url) and not server._alive(st.pid) and server.read_state() is None


def _fake_server_state(cache, pid: int) -> None:
    """A state file whose "server" is the live process ``pid`` (not a Prefect server: never
    signalled, so the tests can use any process)."""
    cache.mkdir(parents=True, exist_ok=True)
    state = server.ServerState(url="http://127.0.0.1:9/api", pid=pid, port=9, home=str(cache), log="x.log",
                               ca_file=None, prefect_version="0", started=0.0)
    (cache / "server.json").write_text(json.dumps(state.__dict__))


def _user(cache, seconds: float) -> subprocess.Popen:
    """Another process that registers as a user of the kept server and exits after ``seconds``."""
    code = (f"import time; from consistentex.flows import server; server._register_user(); print('in', flush=True); "
            f"time.sleep({seconds})")
    p = subprocess.Popen([sys.executable, "-c", code], env={**os.environ, "XDG_CACHE_HOME": str(cache.parent)},
                         stdout=subprocess.PIPE, text=True)
    assert p.stdout.readline().strip() == "in"
    return p


def test_stop_is_refused_while_runs_use_the_server_unless_forced(private_cache):
    keeper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        _fake_server_state(private_cache, keeper.pid)
        user = _user(private_cache, 60)
        try:
            with pytest.raises(server.ServerInUse) as e:
                server.stop_server()
            msg = str(e.value)
            assert f"pid {user.pid} " in msg and "in use by 1 run" in msg and "--wait" in msg and "--force" in msg
            assert "\n" not in msg and server.read_state() is not None  # nothing stopped, state kept
            r = CliRunner().invoke(app, ["server", "stop"])
            assert r.exit_code == 2 and "in use by 1 run" in r.output
            assert server.stop_server(force=True) is None  # not a Prefect server: state removed, nothing signalled
            assert server.read_state() is None and keeper.poll() is None
        finally:
            user.kill()
            user.wait()
        # the user is gone: its file is stale and no longer counts
        _fake_server_state(private_cache, keeper.pid)
        assert server.server_users() == []
    finally:
        keeper.kill()


def test_stop_wait_stops_once_the_runs_have_ended(private_cache):
    import time

    keeper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        _fake_server_state(private_cache, keeper.pid)
        user = _user(private_cache, 1.5)
        said = []
        t0 = time.perf_counter()

        def on_wait(msg):
            said.append(msg)
            # while it waits, a new run does not register (it would keep the wait going)
            assert not server._register_user() and "fd" not in server._USER_FD

        server.stop_server(wait=True, on_wait=on_wait, poll=0.1)
        waited = time.perf_counter() - t0
        assert user.wait(5) == 0 and waited > 0.5  # it waited for the user to end
        assert len(said) == 1 and "waiting for them to end" in said[0] and server.read_state() is None
        assert not server._stopping()  # the mark is gone with the stop
    finally:
        keeper.kill()


def test_watch_calls_back_once_when_the_server_stops_answering():
    import threading

    lost = []
    done = threading.Event()
    w = server.ServerWatch("http://127.0.0.1:9/api", lambda url: (lost.append(url), done.set()), every=0.05, misses=3)
    w.start()
    assert done.wait(10) and lost == ["http://127.0.0.1:9/api"]


def test_no_server_url_left_behind():
    """Runs after the tests above (file order): none of them leaves PREFECT_API_URL behind, which
    would point later tests' subprocesses at a server that is gone."""
    assert "PREFECT_API_URL" not in os.environ and "PREFECT_API_SSL_CERT_FILE" not in os.environ
