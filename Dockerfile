# The Harvest worker image: the project at the versions of constraints.txt, CPU torch, a non-root user.
#   docker build -t harvest-worker .
# docker-compose.yml runs it as `prefect worker start --pool harvest --type process`.
FROM python:3.11-slim-bookworm

ENV PREFECT_SERVER_ANALYTICS_ENABLED=false \
    DO_NOT_TRACK=1 \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    HARVEST_PROJECT_DIR=/opt/harvest

RUN useradd --create-home --uid 1000 --shell /usr/sbin/nologin harvest \
 && install -d -o harvest -g harvest /home/harvest/.cache/harvest

WORKDIR /opt/harvest

# torch first, from the CPU index (the default PyPI wheel pulls in CUDA); `pip install .` then
# finds torch==2.13.0 (constraints.txt) satisfied by 2.13.0+cpu.
RUN pip install torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu

COPY pyproject.toml README.md constraints.txt ./
COPY storage_schemas ./storage_schemas
COPY harvest_tasks ./harvest_tasks
COPY flows ./flows
COPY bench ./bench
# Smoke test from outside the source tree: the installed package, its data files and the CLI.
RUN pip install -c constraints.txt . \
 && cd / && python -c "from storage_schemas.skeleton import load_skeleton; load_skeleton('coco17')" \
 && harvest --help >/dev/null

# Deployment files last: editing them does not reinstall the project.
COPY prefect.yaml ./
COPY deploy ./deploy

USER harvest
EXPOSE 8080
CMD ["prefect", "worker", "start", "--pool", "harvest", "--type", "process", "--with-healthcheck"]
