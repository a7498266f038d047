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
