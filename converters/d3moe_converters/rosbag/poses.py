"""Timestamped SE(3) poses and the tf tree: interpolation and chaining, no ROS types and no files.

Interpolation between two samples is linear in translation and spherical-linear (slerp) in rotation.
Outside a track's time span a lookup clamps to the nearest sample for mounts (static-ish transforms) and
refuses for the ego pose (the converter drops keyframes the ego track does not cover).
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from d3moe_logs.errors import SourceError
from d3moe_logs.geometry import matrix_to_quat_wxyz, quat_wxyz_to_matrix, se3, se3_inverse, slerp_wxyz

IDENTITY_WXYZ = np.array([1.0, 0.0, 0.0, 0.0])


@dataclass(frozen=True, eq=False)
class PoseTrack:
    """``parent_from_child`` over time: sorted, one sample per timestamp, quaternions sign-continuous."""

    times_ns: np.ndarray  # (N,) int64, strictly increasing
    translations_m: np.ndarray  # (N, 3) float64
    rotations_wxyz: np.ndarray  # (N, 4) float64, unit, consecutive dot products >= 0

    @classmethod
    def from_samples(
        cls, times_ns: Sequence[int] | np.ndarray, translations_m: np.ndarray, rotations_wxyz: np.ndarray
    ) -> PoseTrack:
        t = np.asarray(times_ns, dtype=np.int64).reshape(-1)
        p = np.asarray(translations_m, dtype=np.float64).reshape(-1, 3)
        q = np.asarray(rotations_wxyz, dtype=np.float64).reshape(-1, 4)
        if not (len(t) == len(p) == len(q)):
            raise ValueError("PoseTrack: times, translations and rotations must have one row per sample")
        order = np.argsort(t, kind="stable")
        t, p, q = t[order], p[order], q[order]
        if len(t) > 1:  # several samples at one time: the last one received wins
            keep = np.append(t[1:] != t[:-1], True)
            t, p, q = t[keep], p[keep], q[keep]
        norms = np.linalg.norm(q, axis=1, keepdims=True)
        norms[norms == 0] = 1.0
        q = q / norms
        zero = np.all(q == 0, axis=1)
        q[zero] = IDENTITY_WXYZ
        for i in range(1, len(q)):  # hemisphere continuity, so slerp takes the short way
            if float(np.dot(q[i - 1], q[i])) < 0.0:
                q[i] = -q[i]
        return cls(t, p, q)

    def __len__(self) -> int:
        return int(self.times_ns.shape[0])

    @property
    def start_ns(self) -> int:
        return int(self.times_ns[0])

    @property
    def end_ns(self) -> int:
        return int(self.times_ns[-1])

    def covers(self, t_ns: int) -> bool:
        return len(self) > 0 and self.start_ns <= t_ns <= self.end_ns

    def _bracket(self, t_ns: int) -> tuple[int, int, float]:
        """Indices ``i0 <= i1`` around ``t_ns`` (clamped) and the fraction between them."""
        n = len(self)
        if n == 0:
            raise ValueError("empty PoseTrack")
        i1 = int(np.searchsorted(self.times_ns, t_ns, side="left"))
        if i1 <= 0:
            return 0, 0, 0.0
        if i1 >= n:
            return n - 1, n - 1, 0.0
        t0, t1 = int(self.times_ns[i1 - 1]), int(self.times_ns[i1])
        if t1 == t_ns:
            return i1, i1, 0.0
        return i1 - 1, i1, (t_ns - t0) / (t1 - t0)

    def at(self, t_ns: int) -> tuple[np.ndarray, np.ndarray]:
        """(translation (3,), rotation wxyz (4,)) at ``t_ns``, clamped to the track's span."""
        i0, i1, f = self._bracket(int(t_ns))
        if i0 == i1 or f == 0.0:
            return self.translations_m[i0].copy(), self.rotations_wxyz[i0].copy()
        p = (1.0 - f) * self.translations_m[i0] + f * self.translations_m[i1]
        q = slerp_wxyz(self.rotations_wxyz[i0], self.rotations_wxyz[i1], f)
        return p, q

    def matrix_at(self, t_ns: int) -> np.ndarray:
        p, q = self.at(t_ns)
        return se3(quat_wxyz_to_matrix(q), p)

    def position_at(self, t_ns: int) -> np.ndarray:
        i0, i1, f = self._bracket(int(t_ns))
        return (1.0 - f) * self.translations_m[i0] + f * self.translations_m[i1]

    def median_dt_ns(self) -> int:
        if len(self) < 2:
            return 0
        return int(np.median(np.diff(self.times_ns)))


@dataclass(frozen=True)
class TfEdge:
    parent: str
    child: str
    static: bool


class TfTree:
    """Every transform seen on the tf topics, by edge; lookups at any time, chained through the tree.

    A child with more than one parent over the recording breaks the tree; the parent seen most often is
    kept and the others are reported in :attr:`conflicts`.
    """

    def __init__(self) -> None:
        self._dynamic: dict[tuple[str, str], list[tuple[int, tuple[float, ...], tuple[float, ...]]]] = defaultdict(list)
        self._static: dict[tuple[str, str], tuple[np.ndarray, np.ndarray]] = {}
        self._tracks: dict[tuple[str, str], PoseTrack] = {}
        self._parent: dict[str, str] | None = None
        self._frames: set[str] = set()
        self._static_lookups: dict[tuple[str, str], np.ndarray] = {}
        self.conflicts: list[str] = []

    def add(
        self,
        parent: str,
        child: str,
        t_ns: int,
        translation_m: Sequence[float],
        rotation_wxyz: Sequence[float],
        *,
        static: bool,
    ) -> None:
        if not parent or not child or parent == child:
            return
        self._parent = None
        self._static_lookups.clear()
        if static:
            self._static[(parent, child)] = (
                np.asarray(translation_m, dtype=np.float64),
                np.asarray(rotation_wxyz, dtype=np.float64),
            )
        else:
            self._dynamic[(parent, child)].append((int(t_ns), tuple(translation_m), tuple(rotation_wxyz)))
            self._tracks.pop((parent, child), None)

    # -- structure -------------------------------------------------------------------------------
    def _parents(self) -> dict[str, str]:
        if self._parent is None:
            weight: dict[str, dict[str, int]] = defaultdict(dict)
            for (p, c), samples in self._dynamic.items():
                weight[c][p] = weight[c].get(p, 0) + len(samples)
            for p, c in self._static:
                weight[c][p] = weight[c].get(p, 0) + 1
            parent: dict[str, str] = {}
            self.conflicts = []
            for c, ps in weight.items():
                best = max(sorted(ps), key=lambda k: ps[k])
                parent[c] = best
                if len(ps) > 1:
                    self.conflicts.append(f"{c} has parents {', '.join(sorted(ps))}; kept {best}")
            self._parent = parent
            self._frames = set(parent) | set(parent.values())
        return self._parent

    @property
    def frames(self) -> set[str]:
        self._parents()
        return self._frames

    @property
    def empty(self) -> bool:
        return not self._dynamic and not self._static

    def roots(self) -> list[str]:
        par = self._parents()
        return sorted({p for p in par.values() if p not in par})

    def edges(self) -> list[TfEdge]:
        par = self._parents()
        return [TfEdge(p, c, (p, c) not in self._dynamic) for c, p in sorted(par.items())]

    def path_to_root(self, frame: str) -> list[str]:
        """``[frame, parent, grandparent, ..., root]``."""
        par = self._parents()
        out = [frame]
        seen = {frame}
        while out[-1] in par:
            nxt = par[out[-1]]
            if nxt in seen:
                raise SourceError(f"the tf tree has a cycle through {nxt!r}")
            out.append(nxt)
            seen.add(nxt)
        return out

    def moving_frames(self, root: str) -> list[str]:
        """Frames under ``root`` whose chain to it has at least one dynamic transform."""
        out = []
        for f in sorted(self.frames):
            path = self.path_to_root(f)
            if f == root or path[-1] != root:
                continue
            if any((path[i + 1], path[i]) in self._dynamic for i in range(len(path) - 1)):
                out.append(f)
        return out

    def is_dynamic(self, parent: str, child: str) -> bool:
        return (parent, child) in self._dynamic

    # -- values ----------------------------------------------------------------------------------
    def _edge_track(self, parent: str, child: str) -> PoseTrack:
        key = (parent, child)
        tr = self._tracks.get(key)
        if tr is None:
            samples = self._dynamic[key]
            tr = PoseTrack.from_samples(
                [s[0] for s in samples], np.array([s[1] for s in samples]), np.array([s[2] for s in samples])
            )
            self._tracks[key] = tr
        return tr

    def _edge_matrix(self, parent: str, child: str, t_ns: int) -> np.ndarray:
        if (parent, child) in self._dynamic:
            return self._edge_track(parent, child).matrix_at(t_ns)
        p, q = self._static[(parent, child)]
        return se3(quat_wxyz_to_matrix(q), p)

    def root_from(self, frame: str, t_ns: int) -> tuple[str, np.ndarray]:
        """(root name, ``root_from_frame`` 4x4) at ``t_ns`` (dynamic edges clamped to their span)."""
        path = self.path_to_root(frame)
        m = np.eye(4)
        for i in range(len(path) - 1):
            m = self._edge_matrix(path[i + 1], path[i], t_ns) @ m
        return path[-1], m

    def lookup(self, target: str, source: str, t_ns: int) -> np.ndarray | None:
        """``target_from_source`` (4x4) at ``t_ns``, or None when the two frames are not connected.

        Only the edges below the two frames' lowest common ancestor are used; a path made of static
        transforms only is computed once and cached.
        """
        if target == source:
            return np.eye(4)
        frames = self.frames
        if target not in frames or source not in frames:
            return None
        key = (target, source)
        if key in self._static_lookups:
            return self._static_lookups[key]
        up_t, up_s = self.path_to_root(target), self.path_to_root(source)
        if up_t[-1] != up_s[-1]:
            return None
        common = next(f for f in up_s if f in set(up_t))
        edges_t = [(up_t[i + 1], up_t[i]) for i in range(up_t.index(common))]
        edges_s = [(up_s[i + 1], up_s[i]) for i in range(up_s.index(common))]

        def down(edges: list[tuple[str, str]]) -> np.ndarray:  # common_from_frame
            m = np.eye(4)
            for parent, child in edges:
                m = self._edge_matrix(parent, child, t_ns) @ m
            return m

        out = se3_inverse(down(edges_t)) @ down(edges_s)
        if not any(e in self._dynamic for e in edges_t + edges_s):
            self._static_lookups[key] = out
        return out

    def chain_track(self, world: str, ego: str) -> PoseTrack:
        """``world_from_ego`` sampled at every time a dynamic transform of the chain between them was seen.

        Only the span where every dynamic edge of the chain has data is kept (no extrapolation).
        """
        frames = self.frames
        for f in (world, ego):
            if f not in frames:
                known = ", ".join(sorted(frames)) or "none"
                raise SourceError(f"tf frame {f!r} is not in the bag's tf tree (frames: {known})")
        path = self.path_to_root(ego)
        if world not in path:
            raise SourceError(
                f"tf frame {world!r} is not above {ego!r} in the tf tree (chain from {ego}: {' -> '.join(path)})"
            )
        chain = path[: path.index(world) + 1]  # ego ... world
        dyn = [(chain[i + 1], chain[i]) for i in range(len(chain) - 1) if (chain[i + 1], chain[i]) in self._dynamic]
        if not dyn:
            raise SourceError(f"tf {world} -> {ego}: every transform in the chain is static; the ego never moves")
        tracks = [self._edge_track(p, c) for p, c in dyn]
        lo = max(t.start_ns for t in tracks)
        hi = min(t.end_ns for t in tracks)
        times = np.unique(np.concatenate([t.times_ns for t in tracks]))
        times = times[(times >= lo) & (times <= hi)]
        if len(dyn) == 1 and len(chain) == 2:
            tr = tracks[0]
            keep = (tr.times_ns >= lo) & (tr.times_ns <= hi)
            return PoseTrack(tr.times_ns[keep], tr.translations_m[keep], tr.rotations_wxyz[keep])
        mats = []
        for t in times:
            m = np.eye(4)
            for i in range(len(chain) - 1):
                m = self._edge_matrix(chain[i + 1], chain[i], int(t)) @ m
            mats.append(m)
        trans = np.array([m[:3, 3] for m in mats]).reshape(-1, 3)
        quats = np.array([matrix_to_quat_wxyz(m[:3, :3]) for m in mats]).reshape(-1, 4)
        return PoseTrack.from_samples(times, trans, quats)

