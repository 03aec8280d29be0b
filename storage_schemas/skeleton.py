"""Skeletons as data: joint names, the pictorial-structures tree and the left/right pairs.

The tree is given as (parent, child) joint-name edges; it must span every joint exactly once, rooted
at `root`. Skeleton files are TOML under `storage_schemas/skeletons/` (coco17, h36m17, ...).
"""

from __future__ import annotations

import tomllib
from functools import cached_property
from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field, model_validator

from storage_schemas.file_names import name_problem

SKELETON_DIR = Path(__file__).parent / "skeletons"


class Skeleton(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    name: str
    joint_names: tuple[str, ...] = Field(min_length=1)
    root: str
    edges: tuple[tuple[str, str], ...]  # (parent, child) in the PS tree
    symmetric_pairs: tuple[tuple[str, str], ...] = ()  # (left, right)
    root_joints: tuple[str, ...] = ()  # joints whose mean is the body root (pelvis) for 3D regression

    @model_validator(mode="after")
    def _check_tree(self) -> "Skeleton":
        names = list(self.joint_names)
        if len(set(names)) != len(names):
            raise ValueError(f"skeleton {self.name!r}: joint_names are not unique")
        for n in names:
            problem = name_problem(n)
            if problem is not None:  # joint names become file names
                raise ValueError(f"skeleton {self.name!r}: joint name {n!r} {problem}")
        known = set(names)
        for field, pairs in (("edges", self.edges), ("symmetric_pairs", self.symmetric_pairs)):
            for a, b in pairs:
                for n in (a, b):
                    if n not in known:
                        raise ValueError(f"skeleton {self.name!r}: {field} names unknown joint {n!r}")
        for n in (self.root, *self.root_joints):
            if n not in known:
                raise ValueError(f"skeleton {self.name!r}: root names unknown joint {n!r}")
        if len(self.edges) != len(names) - 1:
            raise ValueError(
                f"skeleton {self.name!r}: a tree over {len(names)} joints needs {len(names) - 1} edges, "
                f"got {len(self.edges)}"
            )
        children = [c for _, c in self.edges]
        if self.root in children or len(set(children)) != len(children):
            raise ValueError(f"skeleton {self.name!r}: edges must give every joint but the root one parent")
        parent_of = {c: p for p, c in self.edges}
        for n in names:
            seen, node = set(), n
            while node != self.root:
                if node in seen or node not in parent_of:
                    raise ValueError(f"skeleton {self.name!r}: joint {n!r} does not reach the root {self.root!r}")
                seen.add(node)
                node = parent_of[node]
        return self

    @property
    def num_joints(self) -> int:
        return len(self.joint_names)

    def index(self, joint: str) -> int:
        return self.joint_names.index(joint)

    @cached_property
    def parents(self) -> tuple[int, ...]:
        """parents[j] is the index of j's parent in the tree, -1 for the root."""
        parent_of = {c: p for p, c in self.edges}
        return tuple(-1 if n == self.root else self.index(parent_of[n]) for n in self.joint_names)

    @cached_property
    def edge_indices(self) -> tuple[tuple[int, int], ...]:
        return tuple((self.index(p), self.index(c)) for p, c in self.edges)

    @cached_property
    def flip_permutation(self) -> tuple[int, ...]:
        """Joint permutation that swaps left and right (for flip augmentation and swap detection)."""
        perm = list(range(self.num_joints))
        for left, right in self.symmetric_pairs:
            i, j = self.index(left), self.index(right)
            perm[i], perm[j] = j, i
        return tuple(perm)


def load_skeleton(name_or_path: str | Path) -> Skeleton:
    """Load a skeleton by bundled name ('coco17') or from a TOML file path."""
    path = Path(name_or_path)
    if not path.suffix:
        path = SKELETON_DIR / f"{name_or_path}.toml"
    if not path.exists():
        bundled = sorted(p.stem for p in SKELETON_DIR.glob("*.toml"))
        raise FileNotFoundError(f"skeleton {str(name_or_path)!r} not found (bundled: {', '.join(bundled)})")
    with open(path, "rb") as f:
        data = tomllib.load(f)
    return Skeleton.model_validate(data)
