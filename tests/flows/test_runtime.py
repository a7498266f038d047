"""The loopback Prefect server and worker set-up of consistentex.flows.runtime."""

from __future__ import annotations

import os
import ssl
import urllib.request

import pytest

from consistentex.flows import runtime


def test_small_ca_file_is_a_valid_trust_store(tmp_path):
    path = runtime._small_ca_file(tmp_path)
    assert path and os.path.getsize(path) < 4096
    ctx = ssl.create_default_context(cafile=path)  # raises on an invalid file
    assert ctx.cert_store_stats()["x509_ca"] == 1


def test_lean_server_settings_are_prefect_settings():
    from prefect.settings import Settings

    services = Settings().server.services
    for key, value in runtime.LOOPBACK_SERVER_ENV.items():
        name = key.removeprefix("PREFECT_SERVER_SERVICES_").removesuffix("_ENABLED").lower()
        assert hasattr(services, name), key  # a renamed setting would be ignored silently
        assert value == "false"


def test_worker_env_passes_the_api_and_one_thread(monkeypatch):
    from prefect.settings import PREFECT_API_URL, temporary_settings

    monkeypatch.setenv("PREFECT_API_SSL_CERT_FILE", "/x/ca.pem")
    with temporary_settings(updates={PREFECT_API_URL: "http://127.0.0.1:1/api"}):
        env = runtime.worker_env()
    assert env["PREFECT_API_URL"] == "http://127.0.0.1:1/api" and env["PREFECT_API_SSL_CERT_FILE"] == "/x/ca.pem"
    assert all(env[k] == "1" for k in runtime.THREAD_ENV)


def test_warm_worker_loads_modules_and_kernels():
    done = runtime.warm_worker()
    assert set(done) == {"imports_s", "kernels_s"}
    assert done["kernels_s"] < 30


@pytest.mark.slow
def test_loopback_server_starts_from_a_migrated_template(tmp_path, monkeypatch):
    """First start migrates a fresh database and keeps a copy; the second starts from the copy.
    Both answer /health, set PREFECT_API_URL and the small CA file only inside the block."""
    for k in ("PREFECT_API_URL", "PREFECT_API_SSL_CERT_FILE", "PREFECT_API_DATABASE_CONNECTION_URL",
              "PREFECT_SERVER_DATABASE_CONNECTION_URL"):
        monkeypatch.delenv(k, raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    template = runtime._template_db()
    assert str(template).startswith(str(tmp_path))
    from prefect.settings import PREFECT_API_URL, temporary_settings

    seconds = []
    for _ in range(2):
        # no API configured (a flow test's harness may have set one for this session)
        with temporary_settings(restore_defaults={PREFECT_API_URL}), runtime.ensure_prefect_server() as url:
            assert url.startswith("http://127.0.0.1:") and os.environ["PREFECT_API_URL"] == url
            assert runtime.current_api_url() == url
            with urllib.request.urlopen(f"{url}/health", timeout=5) as r:
                assert r.status == 200
            ca = os.environ["PREFECT_API_SSL_CERT_FILE"]
            assert os.path.isfile(ca)
            seconds.append(runtime.ensure_prefect_server.last_start_seconds)
        assert template.is_file()
        assert "PREFECT_API_URL" not in os.environ and "PREFECT_API_SSL_CERT_FILE" not in os.environ
        assert not os.path.exists(ca)  # the temporary home is gone
    assert seconds[1] < seconds[0]  # measured 14 s -> 6 s


@pytest.mark.slow
def test_a_temporary_server_starts_at_once_and_answers_later(tmp_path, monkeypatch):
    """TemporaryServer.start returns before the server answers (a run works meanwhile); its
    environment for workers started early names it; stop ends it and removes its home."""
    import time

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    monkeypatch.delenv("PREFECT_API_SSL_CERT_FILE", raising=False)
    t0 = time.perf_counter()
    srv = runtime.TemporaryServer.start()
    try:
        assert time.perf_counter() - t0 < 1.0 and not srv.answers()
        env = srv.client_env()
        assert env["PREFECT_API_URL"] == srv.url and os.path.isfile(env["PREFECT_API_SSL_CERT_FILE"])
        assert srv.wait(timeout=120) > 0 and srv.answers()
        with urllib.request.urlopen(f"{srv.url}/health", timeout=5) as r:
            assert r.status == 200
    finally:
        srv.stop()
    assert srv.proc.poll() is not None and not srv.home.exists()
    srv.stop()  # idempotent


def _descendants_alive(pids) -> list[int]:
    return [p for p in pids if os.path.exists(f"/proc/{p}") and
            open(f"/proc/{p}/stat").read().split(")")[-1].split()[0] != "Z"]


@pytest.mark.parametrize("how", ["kill", "term"])
def test_watchdog_ends_its_command_when_the_parent_dies(tmp_path, how):
    """A parent that starts a command under the watchdog and is then SIGKILLed (or whose
    watchdog is SIGTERMed): the command is ended within seconds."""
    import signal
    import subprocess
    import sys
    import time

    pidfile = tmp_path / "pids"
    parent_code = (
        "import os, subprocess, sys, time\n"
        f"w = subprocess.Popen([sys.executable, {str(runtime.WATCHDOG)!r}, str(os.getpid()), '--', sys.executable, "
        "'-c', 'import time; time.sleep(120)'], start_new_session=True)\n"
        "time.sleep(1.0)\n"
        "kids = open(f'/proc/{w.pid}/task/{w.pid}/children').read().split()\n"
        f"open({str(pidfile)!r}, 'w').write(' '.join([str(w.pid)] + kids))\n"
        "time.sleep(120)\n")
    parent = subprocess.Popen([sys.executable, "-c", parent_code])
    t0 = time.perf_counter()
    while not (pidfile.exists() and len(pidfile.read_text().split()) == 2):
        assert time.perf_counter() - t0 < 30, "the watchdog did not start its command"
        time.sleep(0.1)
    watchdog, command = (int(p) for p in pidfile.read_text().split())
    assert _descendants_alive([watchdog, command]) == [watchdog, command]
    if how == "kill":
        parent.kill()
    else:
        os.kill(watchdog, signal.SIGTERM)
    t0 = time.perf_counter()
    while _descendants_alive([watchdog, command]):
        assert time.perf_counter() - t0 < 10, f"still running: {_descendants_alive([watchdog, command])}"
        time.sleep(0.1)
    parent.kill()
    parent.wait()


def test_engine_lines_go_to_the_file_and_not_the_terminal(tmp_path, capfd):
    import logging

    lg = logging.getLogger("distributed.test_routing")
    own = logging.getLogger("consistentex.test_routing")
    console = logging.StreamHandler()
    logging.getLogger("distributed").addHandler(console)
    saved = {n: (logging.getLogger(n).propagate, logging.getLogger(n).level, list(logging.getLogger(n).handlers))
             for n in runtime.ENGINE_LOGGERS}
    try:
        h = runtime.route_engine_logs(tmp_path / "engine.log")
        lg.info("scheduler at tcp://x")
        logging.getLogger("httpx").info("HTTP Request: GET /health")  # per-request noise: not even in the file
        own.warning("a warning of ours")
        h.flush()
        err = capfd.readouterr().err
        text = (tmp_path / "engine.log").read_text()
        assert "scheduler at tcp://x" in text and "distributed.test_routing" in text and "HTTP Request" not in text
        assert "scheduler at" not in err and "a warning of ours" not in text  # ours are not engine lines
        assert own.propagate and console not in logging.getLogger("distributed").handlers
        assert os.environ[runtime.ENGINE_LOG_ENV] == str(tmp_path / "engine.log")
    finally:
        os.environ.pop(runtime.ENGINE_LOG_ENV, None)
        for n, (prop, level, handlers) in saved.items():
            g = logging.getLogger(n)
            g.propagate, g.level, g.handlers = prop, level, handlers


def _blocked(pid: int) -> int:
    """The signal mask of ``pid``'s main thread (``SigBlk`` of /proc/PID/status)."""
    with open(f"/proc/{pid}/status") as f:
        return int(next(ln for ln in f if ln.startswith("SigBlk:")).split()[1], 16)


@pytest.mark.skipif(not os.path.exists("/proc/self/status"), reason="needs /proc")
@pytest.mark.parametrize("how", ["background", "task-runner"])
def test_local_workers_leave_a_ctrl_c_to_the_run(how):
    """A Ctrl-C reaches the terminal's whole process group: a local cluster's worker processes
    must not take it (their KeyboardInterrupt tracebacks buried the run's one-line message). They
    block SIGINT and live through one; the run's own thread takes it as before."""
    import signal
    import time

    before = signal.pthread_sigmask(signal.SIG_BLOCK, set())
    if how == "background":
        cluster = runtime.start_local_cluster(1)
        address, close = cluster.address, cluster.close
    else:
        runner = runtime.dask_task_runner(n_workers=1)
        runner.__enter__()
        address, close = runner._client.scheduler.address, lambda: runner.__exit__(None, None, None)
    try:
        from distributed import Client

        with Client(address, set_as_default=False) as client:
            pids = list(client.run(os.getpid).values())
        assert pids and all(pid != os.getpid() for pid in pids)
        for pid in pids:
            assert _blocked(pid) & (1 << (signal.SIGINT - 1)), f"worker {pid} takes SIGINT"
            os.kill(pid, signal.SIGINT)
        time.sleep(1.0)
        for pid in pids:
            os.kill(pid, 0)  # still there (raises ProcessLookupError otherwise)
        assert signal.pthread_sigmask(signal.SIG_BLOCK, set()) == before  # this thread's mask restored
    finally:
        close()
