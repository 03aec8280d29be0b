"""docker-compose.yml, prefect.yaml, Dockerfile and deploy/ checked against the code: no Docker
needed. They catch a renamed flow, pool or environment variable, an unpinned image, analytics left
on, and a Prefect image that does not match the Prefect we test with."""

from __future__ import annotations

import importlib.util
import re
import shlex
import sys
import tomllib
from pathlib import Path

import prefect
import pytest
import yaml
from tests.conftest import REPO_ROOT

REPO = REPO_ROOT
CODE_DIRS = ("flows", "harvest_tasks", "storage_schemas")
ANALYTICS_OFF = {"PREFECT_SERVER_ANALYTICS_ENABLED": "false", "DO_NOT_TRACK": "1"}


def _interpolate(value: str) -> str:
    """Compose variable interpolation with every variable unset: ${X:-default} -> default."""
    value = re.sub(r"\$\{[A-Za-z_][A-Za-z0-9_]*:?-([^}]*)\}", r"\1", value)
    value = re.sub(r"\$\{[A-Za-z_][A-Za-z0-9_]*\}", "", value)
    return value.replace("$$", "$")


@pytest.fixture(scope="module")
def compose() -> dict:
    return yaml.safe_load((REPO / "docker-compose.yml").read_text())


@pytest.fixture(scope="module")
def services(compose) -> dict:
    return compose["services"]


@pytest.fixture(scope="module")
def prefect_yaml() -> dict:
    return yaml.safe_load((REPO / "prefect.yaml").read_text())


@pytest.fixture(scope="module")
def dockerfile() -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) pairs, continuation lines joined, comments dropped."""
    text = re.sub(r"\\\n", " ", (REPO / "Dockerfile").read_text())
    lines = [line.strip() for line in text.splitlines() if line.strip() and not line.strip().startswith("#")]
    return [(line.split(None, 1)[0].upper(), line.split(None, 1)[1] if " " in line else "") for line in lines]


def _env(service: dict) -> dict[str, str]:
    env = service.get("environment") or {}
    if isinstance(env, list):
        env = dict(item.split("=", 1) if "=" in item else (item, "") for item in env)
    return {k: _interpolate(str(v)) for k, v in env.items()}


def _command(service: dict) -> list[str]:
    command = service.get("command") or []
    return shlex.split(command) if isinstance(command, str) else [_interpolate(str(c)) for c in command]


def _one_shot(name: str, services: dict) -> bool:
    """A job others wait for with service_completed_successfully, never restarted."""
    awaited = any(isinstance(s.get("depends_on"), dict)
                  and s["depends_on"].get(name, {}).get("condition") == "service_completed_successfully"
                  for s in services.values())
    return awaited and str(services[name].get("restart", "no")) == "no"


def _uses_our_image(service: dict) -> bool:
    return "build" in service


def _uses_prefect(service: dict) -> bool:
    return _uses_our_image(service) or str(service.get("image", "")).startswith("prefecthq/prefect")


def _flag(command: list[str], flag: str) -> str:
    assert flag in command, f"{flag} missing from {command}"
    return command[command.index(flag) + 1]


def _dockerfile_env(dockerfile) -> dict[str, str]:
    env: dict[str, str] = {}
    for instruction, args in dockerfile:
        if instruction == "ENV":
            for token in shlex.split(args):
                key, _, value = token.partition("=")
                env[key] = value
    return env


def test_expected_services(services):
    assert {"postgres", "prefect-server", "object-store", "create-buckets", "worker"} <= set(services)


def test_every_service_has_a_healthcheck(services):
    for name, service in services.items():
        if _one_shot(name, services):
            assert "healthcheck" not in service or service["healthcheck"].get("disable"), name
            continue
        check = service.get("healthcheck")
        assert check, f"{name} has no healthcheck"
        assert check.get("test"), f"{name} has no healthcheck"
        assert not check.get("disable"), f"{name} has no healthcheck"


def test_images_are_pinned(services, dockerfile):
    for name, service in services.items():
        if _uses_our_image(service):
            continue
        image = service["image"]
        repository, _, tag = image.rpartition(":")
        assert repository, f"{name}: {image}"
        assert "/" not in tag, f"{name}: {image}"
        assert tag, f"{name}: {image}"
        assert tag != "latest", f"{name}: {image}"
        assert "@" not in repository, f"{name}: {image}"
        assert not tag.isdigit(), f"{name}: {image} pins a major version only"
    minio = [s["image"] for s in services.values() if "minio" in str(s.get("image", ""))]
    assert minio, minio
    assert all(re.fullmatch(r"quay\.io/minio/minio:RELEASE\.\d{4}-\d\d-\d\dT\d\d-\d\d-\d\dZ", i) for i in minio), minio
    assert services["postgres"]["image"].startswith("postgres:16.")
    base = next(args for instruction, args in dockerfile if instruction == "FROM").split()[0]
    assert base.startswith("python:3.11-slim"), base
    assert not base.endswith(":latest"), base


def test_our_image_is_tagged_with_the_project_version(services):
    version = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["version"]
    ours = {s["image"] for s in services.values() if _uses_our_image(s)}
    assert ours == {f"harvest-worker:{version}"}
    assert all(s["build"].get("dockerfile", "Dockerfile") == "Dockerfile" for s in services.values() if _uses_our_image(s))


def test_prefect_versions_match_the_installed_prefect(services, prefect_yaml, dockerfile):
    image = services["prefect-server"]["image"]
    assert image == f"prefecthq/prefect:{prefect.__version__}-python3.11", (image, prefect.__version__)
    assert str(prefect_yaml["prefect-version"]) == prefect.__version__
    pins = (REPO / "constraints.txt").read_text().split()
    assert f"prefect=={prefect.__version__}" in pins
    base = next(args for instruction, args in dockerfile if instruction == "FROM").split()[0]
    assert image.rsplit("-python", 1)[1] == base.split(":")[1].split("-")[0]  # same Python in server and worker


def test_prefect_server_runs_on_postgres(services):
    server = services["prefect-server"]
    assert _command(server)[:3] == ["prefect", "server", "start"]
    assert _flag(_command(server), "--host") == "0.0.0.0"
    url = _env(server)["PREFECT_API_DATABASE_CONNECTION_URL"]
    match = re.fullmatch(r"postgresql\+asyncpg://(\w+):([^@]+)@([\w-]+):5432/(\w+)", url)
    assert match, url
    user, password, host, database = match.groups()
    postgres = _env(services["postgres"])
    assert host == "postgres"
    assert (user, password, database) == (postgres["POSTGRES_USER"], postgres["POSTGRES_PASSWORD"], postgres["POSTGRES_DB"])
    assert server["depends_on"]["postgres"]["condition"] == "service_healthy"
    assert "/api/health" in " ".join(server["healthcheck"]["test"])


def test_state_lives_in_named_volumes(compose, services):
    declared = set(compose.get("volumes") or {})
    for name in ("postgres", "object-store"):
        mounts = [str(v).split(":")[0] for v in services[name].get("volumes", [])]
        assert mounts, (name, mounts)
        assert all(m in declared for m in mounts), (name, mounts)


def test_depends_on_names_real_services(services):
    for name, service in services.items():
        depends = service.get("depends_on") or {}
        for other, spec in (depends.items() if isinstance(depends, dict) else ((d, {}) for d in depends)):
            assert other in services, (name, other)
            if spec.get("condition") == "service_completed_successfully":
                assert _one_shot(other, services), other
            elif spec.get("condition") == "service_healthy":
                assert "healthcheck" in services[other], other


def test_worker_polls_the_pool_of_prefect_yaml(services, prefect_yaml, dockerfile):
    pools = {d["work_pool"]["name"] for d in prefect_yaml["deployments"]}
    assert len(pools) == 1
    pool = pools.pop()
    worker = _command(services["worker"])
    assert worker[:3] == ["prefect", "worker", "start"]
    assert _flag(worker, "--pool") == pool
    assert _flag(worker, "--type") == "process"
    cmd = next(args for instruction, args in dockerfile if instruction == "CMD")
    image_default = yaml.safe_load(cmd)  # exec form is a JSON (so YAML) list
    assert _flag(image_default, "--pool") == pool
    assert _flag(image_default, "--type") == "process"
    assert f'pool="${{HARVEST_WORK_POOL:-{pool}}}"' in (REPO / "deploy" / "register.sh").read_text()


def test_environment_the_code_reads_is_set(services, prefect_yaml):
    code = "\n".join(p.read_text() for d in CODE_DIRS for p in (REPO / d).rglob("*.py"))
    read_by_code = set(re.findall(r"[\"'](HARVEST_[A-Z0-9_]+)[\"']", code))
    assert "HARVEST_S3_ENDPOINT" in read_by_code  # the store's endpoint variable (harvest_tasks/store/uris.py)
    worker = _env(services["worker"])
    assert read_by_code <= set(worker), f"not set for the worker: {read_by_code - set(worker)}"

    assert worker["HARVEST_S3_ENDPOINT"] == "http://object-store:9000"
    assert worker["PREFECT_API_URL"] == "http://prefect-server:4200/api"
    assert _flag(_command(services["prefect-server"]), "--port") == "4200"
    minio = _env(services["object-store"])
    for name, service in services.items():
        if _uses_our_image(service):
            env = _env(service)
            assert env["PREFECT_API_URL"] == worker["PREFECT_API_URL"], name
            assert env["HARVEST_S3_ENDPOINT"] == worker["HARVEST_S3_ENDPOINT"], name
            assert (env["AWS_ACCESS_KEY_ID"], env["AWS_SECRET_ACCESS_KEY"]) == (minio["MINIO_ROOT_USER"], minio["MINIO_ROOT_PASSWORD"]), name


def test_prefect_yaml_placeholders_are_provided(services, prefect_yaml, dockerfile):
    """{{ $X }} in deployments resolve at registration; in pull steps, on the worker at run time."""
    placeholders = lambda section: set(re.findall(r"\{\{\s*\$([A-Z0-9_]+)\s*\}\}", yaml.safe_dump(section)))  # noqa: E731
    register_env = _env(services["register-deployments"])
    assert placeholders(prefect_yaml["deployments"]) <= set(register_env)
    pull_vars = placeholders(prefect_yaml.get("pull"))
    assert pull_vars <= set(_env(services["worker"])) | set(_dockerfile_env(dockerfile))
    assert _command(services["register-deployments"]) == ["bash", "deploy/register.sh"]
    workdir = next(args for instruction, args in dockerfile if instruction == "WORKDIR")
    assert _env(services["worker"]).get("HARVEST_PROJECT_DIR", workdir) == workdir == _dockerfile_env(dockerfile)["HARVEST_PROJECT_DIR"]


def test_buckets_created_for_the_configured_uris(services):
    command = _command(services["create-buckets"])
    assert command[:2] == ["python", "deploy/create_buckets.py"]
    env = _env(services["worker"])
    buckets = {arg.removeprefix("s3://").split("/")[0] for arg in command[2:]}
    for uri in (env["HARVEST_SESSIONS_ROOT"], env["HARVEST_STORE_URI"]):
        assert uri.startswith("s3://"), uri
        assert uri.removeprefix("s3://").split("/")[0] in buckets, uri


def test_analytics_off_everywhere(services, dockerfile):
    for name, service in services.items():
        if _uses_prefect(service):
            env = _env(service)
            assert {k: env.get(k) for k in ANALYTICS_OFF} == ANALYTICS_OFF, name
    env = _dockerfile_env(dockerfile)
    assert {k: env.get(k) for k in ANALYTICS_OFF} == ANALYTICS_OFF
    register = (REPO / "deploy" / "register.sh").read_text()
    assert "PREFECT_SERVER_ANALYTICS_ENABLED=false" in register
    assert "DO_NOT_TRACK=1" in register


def test_schedule_is_a_valid_cron(services, prefect_yaml):
    from prefect.client.schemas.schedules import CronSchedule

    scan = next(d for d in prefect_yaml["deployments"] if d["name"] == "scan-sessions")
    assert [s["cron"] for s in scan["schedules"]] == ["{{ $HARVEST_SCAN_CRON }}"]
    default = _env(services["register-deployments"])["HARVEST_SCAN_CRON"]
    CronSchedule(cron=default, timezone=scan["schedules"][0].get("timezone", "UTC"))
    script_default = re.search(r'HARVEST_SCAN_CRON:-([^}"]+)', (REPO / "deploy" / "register.sh").read_text()).group(1)
    CronSchedule(cron=script_default)


@pytest.mark.parametrize("name", ["scan-sessions", "harvest-session"])
def test_deployment_entrypoints_are_flows(prefect_yaml, name):
    deployment = next(d for d in prefect_yaml["deployments"] if d["name"] == name)
    path, function = deployment["entrypoint"].split(":")
    module_name = "_entrypoint_" + path.replace("/", "_").removesuffix(".py")
    spec = importlib.util.spec_from_file_location(module_name, REPO / path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[module_name] = module
    try:
        spec.loader.exec_module(module)
    finally:
        sys.modules.pop(module_name, None)
    flow = getattr(module, function)
    assert isinstance(flow, prefect.Flow), f"{deployment['entrypoint']} is not a Prefect flow"
    accepted = set(flow.parameters.properties)
    assert set(deployment.get("parameters") or {}) <= accepted, (accepted, deployment.get("parameters"))
    missing = set(flow.parameters.required or []) - set(deployment.get("parameters") or {})
    assert missing <= {"session_path"}, f"{name}: required parameters without a value: {missing}"


def test_dockerfile_installs_the_project(dockerfile):
    runs = " && ".join(args for instruction, args in dockerfile if instruction == "RUN")
    torch_pin = next(pin for pin in (REPO / "constraints.txt").read_text().split() if pin.startswith("torch=="))
    assert f"pip install {torch_pin} --index-url https://download.pytorch.org/whl/cpu" in runs
    assert runs.index("download.pytorch.org") < runs.index("pip install -c constraints.txt .")
    users = [args for instruction, args in dockerfile if instruction == "USER"]
    assert users
    assert users[-1] not in ("root", "0")
    copied = " ".join(args for instruction, args in dockerfile if instruction == "COPY")
    packages = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"]["find"]["include"]
    for needed in [p.rstrip("*") for p in packages] + ["pyproject.toml", "constraints.txt", "prefect.yaml", "deploy"]:
        assert needed in copied, f"the image lacks {needed}"
    ignored = [line.strip() for line in (REPO / ".dockerignore").read_text().splitlines()
               if line.strip() and not line.startswith("#")]
    for needed in [p.rstrip("*") for p in packages] + ["pyproject.toml", "README.md", "constraints.txt", "prefect.yaml",
                                                       "deploy"]:
        assert needed not in ignored, f".dockerignore drops {needed}"
    assert ".venv" in ignored
    assert ".git" in ignored
