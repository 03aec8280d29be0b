"""The deployment, started natively: PostgreSQL, `prefect server start` on it, a local S3 server
(moto), the work pool and deployments registered by deploy/register.sh from prefect.yaml, and a
process worker. A synthetic session is harvested through `run_deployment` and its results are
read back from S3.

Needs PostgreSQL's server binaries (Debian: `apt-get install postgresql`; .ci/run installs them).
Without them the test skips, except under CI, where it fails. Set HARVEST_TEST_DATABASE_URL
(postgresql+asyncpg://...) to use a running server instead of a throwaway cluster.
"""

from __future__ import annotations

import glob
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
import uuid
from pathlib import Path

import numpy as np
import pytest

from tests.conftest import REPO_ROOT, skip_or_fail
from harvest_tasks.products.rounds import finished_round_group

REPO = REPO_ROOT
BIN = Path(sys.executable).parent
POOL = "harvest"

pytestmark = [pytest.mark.server, pytest.mark.slow, pytest.mark.timeout(480)]

TIMINGS: dict[str, float] = {}


def _unavailable(reason: str):
    skip_or_fail(f"{reason} (.ci/run installs it)")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _clean_env(**extra: str) -> dict[str, str]:
    """This environment without any Prefect or AWS settings of the developer's, plus `extra`."""
    env = {k: v for k, v in os.environ.items()
           if not k.startswith(("PREFECT_", "AWS_", "HARVEST_")) and not k.startswith("PYTEST_")}
    env.update(PREFECT_SERVER_ANALYTICS_ENABLED="false", DO_NOT_TRACK="1",
               PATH=f"{BIN}{os.pathsep}{env.get('PATH', '')}", **extra)
    return env


class Service:
    """A process of ours in its own session, so that it and its children stop together."""

    def __init__(self, name: str, args: list[str], env: dict[str, str], log_dir: Path, **kwargs):
        self.name = name
        self.log_path = log_dir / f"{name}.log"
        self.log = open(self.log_path, "wb")
        self.proc = subprocess.Popen(args, env=env, stdout=self.log, stderr=subprocess.STDOUT,
                                     stdin=subprocess.DEVNULL, start_new_session=True, **kwargs)

    def tail(self, lines: int = 40) -> str:
        self.log.flush()
        return "\n".join(self.log_path.read_text(errors="replace").splitlines()[-lines:])

    def check_alive(self) -> None:
        if self.proc.poll() is not None:
            raise AssertionError(f"{self.name} exited with {self.proc.returncode}:\n{self.tail()}")

    def stop(self, sig: int = signal.SIGTERM, grace: float = 20) -> None:
        if self.proc.poll() is None:
            try:
                os.killpg(self.proc.pid, sig)  # the group we started: its id is our child's pid
            except ProcessLookupError:
                pass
            try:
                self.proc.wait(grace)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait(10)
        self.log.close()


def _wait_until(what: str, ready, timeout: float, service: Service | None = None, interval: float = 0.5):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if service is not None:
            service.check_alive()
        try:
            if ready():
                return
        except OSError:
            pass
        time.sleep(interval)
    raise AssertionError(f"{what} not ready after {timeout:.0f} s" + (f":\n{service.tail()}" if service else ""))


def _http_ok(url: str) -> bool:
    with urllib.request.urlopen(url, timeout=5) as response:
        return response.status == 200


def _postgres_bindir() -> Path | None:
    if os.environ.get("HARVEST_TEST_PG_BINDIR"):
        candidates = [os.environ["HARVEST_TEST_PG_BINDIR"]]
    else:
        candidates = sorted(glob.glob("/usr/lib/postgresql/*/bin"), key=lambda p: int(Path(p).parent.name) if Path(p).parent.name.isdigit() else 0,
                            reverse=True)
        if shutil.which("initdb"):
            candidates.insert(0, str(Path(os.path.realpath(shutil.which("initdb"))).parent))
    for candidate in candidates:
        if all((Path(candidate) / tool).exists() for tool in ("initdb", "postgres", "pg_isready", "createdb")):
            return Path(candidate)
    return None


@pytest.fixture(scope="module")
def postgres_url():
    """A throwaway PostgreSQL cluster on 127.0.0.1 with a database for Prefect; torn down after."""
    if os.environ.get("HARVEST_TEST_DATABASE_URL"):
        yield os.environ["HARVEST_TEST_DATABASE_URL"]
        return
    bindir = _postgres_bindir()
    if bindir is None:
        _unavailable("PostgreSQL server binaries not found (apt-get install postgresql)")
    started = time.perf_counter()
    user_kwargs: dict = {}
    data_root = Path(tempfile.mkdtemp(prefix="harvest-pg-"))
    if os.geteuid() == 0:  # initdb and postgres refuse to run as root
        import pwd

        try:
            postgres_user = pwd.getpwnam("postgres")
        except KeyError:
            _unavailable("running as root and there is no 'postgres' user to run PostgreSQL as")
        os.chown(data_root, postgres_user.pw_uid, postgres_user.pw_gid)
        user_kwargs = {"user": postgres_user.pw_uid, "group": postgres_user.pw_gid, "extra_groups": []}
    data = data_root / "data"
    env = _clean_env(LC_ALL="C.UTF-8", LANG="C.UTF-8")
    subprocess.run([bindir / "initdb", "-D", data, "-U", "prefect", "--auth=trust", "-E", "UTF8", "--no-sync"],
                   env=env, check=True, capture_output=True, timeout=120, cwd=data_root, **user_kwargs)
    port = _free_port()
    server = Service("postgres", [str(bindir / "postgres"), "-D", str(data), "-p", str(port), "-k", str(data_root),
                                  "-c", "listen_addresses=127.0.0.1", "-c", "fsync=off",
                                  "-c", "synchronous_commit=off", "-c", "full_page_writes=off"],
                     env, data_root, cwd=data_root, **user_kwargs)
    try:
        _wait_until("postgres", lambda: subprocess.run(
            [bindir / "pg_isready", "-h", "127.0.0.1", "-p", str(port), "-U", "prefect"],
            capture_output=True, env=env).returncode == 0, 60, server)
        subprocess.run([bindir / "createdb", "-h", "127.0.0.1", "-p", str(port), "-U", "prefect", "prefect"],
                       env=env, check=True, capture_output=True, timeout=60)
        TIMINGS["postgres_start"] = time.perf_counter() - started
        yield f"postgresql+asyncpg://prefect@127.0.0.1:{port}/prefect"
    finally:
        server.stop(signal.SIGINT)  # fast shutdown
        shutil.rmtree(data_root, ignore_errors=True)


@pytest.fixture(scope="module")
def deployment(postgres_url, tmp_path_factory):
    """Prefect server on PostgreSQL, moto S3, registered deployments and a process worker."""
    try:
        import moto  # noqa: F401  (the server runs as `python -m moto.server`)
    except ImportError:
        _unavailable("moto[server] is not installed (pip install -e '.[test]')")
    root = tmp_path_factory.mktemp("deployment")
    logs = root / "logs"
    logs.mkdir()
    services: list[Service] = []
    try:
        started = time.perf_counter()
        s3_port = _free_port()
        s3 = Service("moto", [sys.executable, "-m", "moto.server", "-H", "127.0.0.1", "-p", str(s3_port)],
                     _clean_env(), logs)
        services.append(s3)
        api_port = _free_port()
        api_url = f"http://127.0.0.1:{api_port}/api"
        server = Service("prefect-server", [str(BIN / "prefect"), "server", "start", "--host", "127.0.0.1",
                                            "--port", str(api_port)],
                         _clean_env(PREFECT_HOME=str(root / "server-home"),
                                    PREFECT_API_DATABASE_CONNECTION_URL=postgres_url,
                                    PREFECT_UI_ENABLED="false", PREFECT_LOGGING_LEVEL="WARNING"), logs)
        services.append(server)
        s3_endpoint = f"http://127.0.0.1:{s3_port}"
        _wait_until("moto S3 server", lambda: _http_ok(s3_endpoint + "/moto-api/"), 60, s3)
        _wait_until("prefect server", lambda: _http_ok(api_url + "/health"), 180, server, interval=1)
        TIMINGS["prefect_server_and_s3_start"] = time.perf_counter() - started

        bucket = f"harvest-{uuid.uuid4().hex[:8]}"
        s3_env = {"HARVEST_S3_ENDPOINT": s3_endpoint, "AWS_ACCESS_KEY_ID": "testing",
                  "AWS_SECRET_ACCESS_KEY": "testing", "AWS_DEFAULT_REGION": "us-east-1"}
        store_uri = f"s3://{bucket}/store"
        client_env = _clean_env(PREFECT_API_URL=api_url, PREFECT_HOME=str(root / "client-home"), **s3_env)
        subprocess.run([sys.executable, str(REPO / "deploy" / "create_buckets.py"), bucket],
                       env=client_env, check=True, capture_output=True, timeout=60)

        started = time.perf_counter()
        names = ["harvest-session"] + (["scan-sessions"] if (REPO / "flows" / "scan_sessions.py").exists() else [])
        register = subprocess.run(
            ["bash", str(REPO / "deploy" / "register.sh"), *names],
            env={**client_env, "PREFECT": str(BIN / "prefect"), "HARVEST_STORE_URI": store_uri,
                 "HARVEST_SESSIONS_ROOT": str(root / "sessions"), "HARVEST_SCAN_CRON": "0 0 1 1 *"},
            capture_output=True, text=True, timeout=240, cwd=root)
        assert register.returncode == 0, f"deploy/register.sh failed:\n{register.stdout[-3000:]}\n{register.stderr[-3000:]}"
        TIMINGS["register_deployments"] = time.perf_counter() - started

        started = time.perf_counter()
        health_port = _free_port()
        worker = Service("worker", [str(BIN / "prefect"), "worker", "start", "--pool", POOL, "--type", "process",
                                    "--name", "test-worker", "--with-healthcheck"],
                         _clean_env(PREFECT_API_URL=api_url, PREFECT_HOME=str(root / "worker-home"),
                                    HARVEST_PROJECT_DIR=str(REPO), HARVEST_CACHE=str(root / "cache"),
                                    PREFECT_WORKER_QUERY_SECONDS="1", PREFECT_WORKER_WEBSERVER_HOST="127.0.0.1",
                                    PREFECT_WORKER_WEBSERVER_PORT=str(health_port), **s3_env),
                         logs, cwd=root)
        services.append(worker)
        _wait_until("worker healthcheck", lambda: _http_ok(f"http://127.0.0.1:{health_port}/health"), 90, worker)
        TIMINGS["worker_start"] = time.perf_counter() - started
        yield {"api_url": api_url, "store_uri": store_uri, "bucket": bucket, "s3_env": s3_env, "root": root,
               "worker": worker, "server": server}
    finally:
        for service in reversed(services):
            service.stop()
        print("\ndeployment timings (s): " + json.dumps({k: round(v, 1) for k, v in TIMINGS.items()}), file=sys.stderr)


def _run(deployment, name: str, parameters: dict, timeout: float = 240):
    from prefect.deployments import run_deployment
    from prefect.settings import PREFECT_API_URL, temporary_settings

    started = time.perf_counter()
    with temporary_settings({PREFECT_API_URL: deployment["api_url"]}):
        flow_run = run_deployment(name, parameters=parameters, timeout=timeout, poll_interval=1, as_subflow=False)
    seconds = time.perf_counter() - started
    deployment["worker"].check_alive()
    assert flow_run.state is not None, (
        f"{name}: {flow_run.state!r}\nworker log:\n{deployment['worker'].tail(80)}")
    assert flow_run.state.is_completed(), (
        f"{name}: {flow_run.state!r}\nworker log:\n{deployment['worker'].tail(80)}")
    assert flow_run.work_pool_name == POOL
    return flow_run, seconds


def _read_round(deployment, store_uri: str, session_id: str):

    with pytest.MonkeyPatch.context() as mp:
        for key, value in deployment["s3_env"].items():
            mp.setenv(key, value)
        mp.delenv("AWS_ENDPOINT_URL", raising=False)
        group = finished_round_group(store_uri, session_id)
        return {name: np.asarray(group[name][:]) for name in ("mean", "selected")}, dict(group.attrs)


@pytest.mark.slow
def test_run_deployment_harvests_into_s3(deployment):
    from harvest_tasks.synthetic.scenes import make_synthetic_session

    synthetic = make_synthetic_session(deployment["root"] / "sessions" / "walk", num_frames=8, seed=0)
    flow_run, seconds = _run(deployment, "harvest-session/harvest-session",
                             {"session_path": str(synthetic.path), "config": {"chunk_frames": 4}})
    TIMINGS["harvest_session_run"] = seconds
    assert flow_run.parameters["store_uri"] == deployment["store_uri"]  # the deployment's default

    arrays, attrs = _read_round(deployment, deployment["store_uri"], "walk")
    assert arrays["mean"].shape == (synthetic.joints3d.shape[0], 1, *synthetic.joints3d.shape[1:])  # one person
    error = np.linalg.norm(arrays["mean"][:, 0] - synthetic.joints3d, axis=-1)
    assert np.isfinite(error).all()
    assert error.mean() < 0.06
    assert arrays["selected"].any()
    assert set(attrs["stages"]) >= {"evidence", "persons", "cubes", "limbs", "ps", "selection"}


@pytest.mark.slow
def test_scan_sessions_deployment_harvests_new_sessions(deployment):
    from harvest_tasks.synthetic.scenes import make_synthetic_session

    sessions_root = deployment["root"] / "scan-root"
    make_synthetic_session(sessions_root / "scanned", num_frames=8, seed=1)
    store_uri = f"s3://{deployment['bucket']}/scanned-store"
    _, seconds = _run(deployment, "scan-sessions/scan-sessions", {"sessions_root": str(sessions_root), "store_uri": store_uri})
    TIMINGS["scan_sessions_run"] = seconds
    arrays, _ = _read_round(deployment, store_uri, "scanned")
    assert np.isfinite(arrays["mean"]).all()
