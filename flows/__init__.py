"""The Prefect layer (thin: wiring only) and the command line.

Prefect's anonymous usage reporting is off for everything imported from here, before Prefect
itself is imported: the one place that sets it for the code (the Makefile, Dockerfile and compose
file set it for their processes too)."""

import os

os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
os.environ.setdefault("DO_NOT_TRACK", "1")
