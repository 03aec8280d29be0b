"""Every person in the room, from per-view 2D people: grouping one view's joint candidates into people
(`paf_grouping`), associating the 2D people of all views into 3D people frame by frame from the
geometry of the calibrated rig alone (`association`), and giving each 3D person a stable identity
over time (`tracking`). Pure functions over numpy arrays and a `CameraGroup`; no store, no Prefect.
"""
