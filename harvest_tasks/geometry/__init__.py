"""Camera geometry: Rodrigues rotations, OpenCV distortion, projection, triangulation (pure torch,
in `rotation`, `distortion`, `projection`, `triangulation`), the numpy `Camera` / `CameraGroup`
API over them (`camera`, which imports torch only when it computes) and square crops (`crops`).
Import from the modules: this package imports nothing, so loading a calibration does not load torch."""
