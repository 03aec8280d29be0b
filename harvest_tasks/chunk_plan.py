"""`ChunkPlan`: a round's frames cut into chunks of `chunk_frames`, the unit of work the flow's
tasks, the stages and the evidence adapters share; every array of a round is chunked along
frames by it."""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["ChunkPlan"]


@dataclass(frozen=True)
class ChunkPlan:
    """Frames [start, stop) cut into chunks of `chunk_frames`; every array chunk follows it."""

    start: int
    stop: int
    chunk_frames: int

    @property
    def num_frames(self) -> int:
        return self.stop - self.start

    @property
    def num_chunks(self) -> int:
        return -(-self.num_frames // self.chunk_frames)

    def chunk(self, index: int) -> slice:
        """Local (store) frame slice of chunk `index`; store frame 0 is session frame `start`."""
        lo = index * self.chunk_frames
        return slice(lo, min(lo + self.chunk_frames, self.num_frames))

    def session_frames(self, index: int) -> range:
        """Session frame indices of chunk `index` (its store frames shifted by `start`)."""
        local = self.chunk(index)
        return range(self.start + local.start, self.start + local.stop)
