"""Every person in the room, from per-view 2D people: grouping full-frame heatmaps' joint
candidates into each view's people by the rig's geometry (`bottom_up`), associating the 2D people of
all views into 3D people frame by frame from the geometry of the calibrated rig alone
(`association`), giving each 3D person a stable identity over time (`tracking`), and each person's
PS inputs from its own 2D joints (`person_ps`). Pure functions over numpy arrays and a
`CameraGroup`; no store, no Prefect.
"""
