"""Create the S3 buckets the deployment uses (idempotent): the compose `create-buckets` job.

    python deploy/create_buckets.py BUCKET...

The endpoint comes from HARVEST_S3_ENDPOINT and the credentials from the standard AWS variables,
exactly as the pipeline's store (harvest_tasks/store/layout.py) reads them, so a bucket this script
can create is one the worker can write to.
"""

from __future__ import annotations

import os
import sys
import time


def create_buckets(buckets: list[str], attempts: int = 30, delay: float = 2.0) -> None:
    import s3fs

    endpoint = os.environ.get("HARVEST_S3_ENDPOINT") or os.environ.get("AWS_ENDPOINT_URL")
    fs = s3fs.S3FileSystem(client_kwargs={"endpoint_url": endpoint} if endpoint else {}, skip_instance_cache=True)
    for attempt in range(attempts):
        try:
            existing = {entry.rstrip("/") for entry in fs.ls("", refresh=True)}
            break
        except OSError as err:  # the store is still starting
            if attempt == attempts - 1:
                raise SystemExit(f"create_buckets: cannot reach {endpoint}: {err}") from None
            time.sleep(delay)
    for bucket in dict.fromkeys(buckets):
        if bucket in existing:
            print(f"bucket {bucket} exists")
            continue
        try:
            fs.mkdir(bucket)
            print(f"bucket {bucket} created")
        except FileExistsError:  # made meanwhile by another job
            print(f"bucket {bucket} exists")


def main(argv: list[str]) -> int:
    if not argv:
        print("usage: create_buckets.py BUCKET...", file=sys.stderr)
        return 2
    create_buckets([b.removeprefix("s3://").strip("/") for b in argv])
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
