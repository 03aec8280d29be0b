"""Scheduled scanning: list the session directories under a root (local or s3://), and harvest
the ones that are new or changed since they were last harvested into the store."""

from __future__ import annotations

from prefect import flow, get_run_logger, task

from flows.failures import retry_transient
from flows.harvest_session import harvest_session
from harvest_tasks.session.sources import SessionEntry, list_sessions, materialize_session
from harvest_tasks.store.layout import open_session
from storage_schemas.configs import load_config

RETRIES = {"retries": 3, "retry_delay_seconds": [2, 10, 30], "retry_condition_fn": retry_transient}


@task(name="list-sessions", **RETRIES)
def list_sessions_task(sessions_root: str) -> list[SessionEntry]:
    return list_sessions(sessions_root)


@task(name="fetch-session", task_run_name="fetch {entry.session_id}", **RETRIES)
def materialize_task(entry: SessionEntry) -> str:
    return str(materialize_session(entry))


@task(name="last-digest", task_run_name="last digest of {session_id}", **RETRIES)
def last_digest_task(store_uri: str, session_id: str) -> str | None:
    """The digest of the session's files when it was last harvested into the store; None if never."""
    try:
        return open_session(store_uri, session_id, mode="r").attrs.get("scan_digest")
    except ValueError:
        return None


@task(name="record-digest", task_run_name="record digest of {session_id}", **RETRIES)
def record_digest_task(store_uri: str, session_id: str, digest: str) -> None:
    open_session(store_uri, session_id).attrs["scan_digest"] = digest


@flow(name="scan-sessions", flow_run_name="scan {sessions_root}", log_prints=True)
def scan_sessions(sessions_root: str, store_uri: str, config_path: str | None = None) -> dict[str, str]:
    """Returns {session_id: "harvested" | "unchanged" | "failed: reason"}."""
    logger = get_run_logger()
    config = load_config(config_path)
    outcome: dict[str, str] = {}
    for entry in list_sessions_task(sessions_root):
        if last_digest_task(store_uri, entry.session_id) == entry.digest:
            outcome[entry.session_id] = "unchanged"
            continue
        try:
            local = materialize_task(entry)
            harvest_session(local, store_uri, config)
        except Exception as err:  # one bad session must not stop the scan of the others
            logger.error("session %s failed: %s", entry.session_id, err)
            outcome[entry.session_id] = f"failed: {str(err).splitlines()[0] if str(err) else type(err).__name__}"
            continue
        record_digest_task(store_uri, entry.session_id, entry.digest)
        outcome[entry.session_id] = "harvested"
    logger.info("scan of %s: %s", sessions_root, outcome)
    return outcome
