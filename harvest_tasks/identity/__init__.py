"""The identity model: who is who over the whole session, from each frame's 3D people.

Pure functions over arrays, no store and no Prefect: `identify_people` (identities.py) merges each
frame's doubles (doubles.py), builds confident tracklets frame to frame (tracklets.py), prices
every link between them (link_costs.py) and links them by one exact min-cost flow over the session
(linking.py, min_cost_paths.py), `persons = N` its capacity. `continue_identity` (continuation.py)
decides at once, by the same rules, which of a frame's detections continues one known identity
after a gap: the one-subject video tracker's re-bootstraps. docs/method.md, Several people, says
why each step is as it is.
"""

from harvest_tasks.identity.continuation import Continuation, continue_identity
from harvest_tasks.identity.identities import Identities, IdentitySummary, Lineage, identify_people

__all__ = ["Continuation", "Identities", "IdentitySummary", "Lineage", "continue_identity", "identify_people"]
