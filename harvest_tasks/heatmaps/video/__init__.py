"""Frames of one camera: a video file (decoded with PyAV, FFmpeg's libraries) or an image folder
(`images/<camera>/`). Import from the modules: `opening` (open a path as a `FrameSource`, count
its frames, the frames every camera has), `frame_source` (the interface and `VideoError`),
`decoding` (video files), `frame_index` (where a video's frames are, cached across processes),
`decoder_pool` (decoders kept open between sources of the same video), `image_folder`."""
