"""The surfel map: an unordered structure-of-arrays store with growing capacity (paper Sec. II-C).

Every surfel has a position v and normal n (map frame), colour, radius r, confidence c, the frame index of its
last update (``timestamp``) and of its creation (``created``). The float attributes are stored one surfel per
row of a (capacity, 11) tensor (x y z nx ny nz r g b radius confidence) and the frame indices in a (capacity, 2)
int64 tensor, so one surfel's attributes are contiguous (random access by surfel index touches one cache line, not
eleven). The API is structure-of-arrays: ``attrs`` is the (11, N) transposed view, the named fields are its row
views ((3,N) or (N,)), gather/scatter move (11, K) columns. Capacity doubles when full: appending is amortised O(1).

Active / inactive window (ElasticFusion): the rows are split at ``active_start``. Rows ``[0, active_start)`` are
the ARCHIVE (inactive surfels: not seen for longer than the fusion's ``active_window``; kept, exported, not
rendered for the prediction nor fused into); rows ``[active_start, len)`` are the working set (rendered, fused,
pruned), new surfels are appended after it. ``window_pass`` moves the surfels not updated within the window from
the working set to the end of the archive (one stable partition of the working set: O(working set), not O(map)).
The archive is tiled by BATCHES (contiguous row ranges with the bounding box of their positions, one per
window pass, consecutive small ones merged), so ``archive_rows(lo, hi)`` finds the archived surfels near a region
without touching the rest. ``reactivate`` copies archived surfels back to the end of the working set (a revisit:
the frame fuses into them instead of creating new ones) and marks their archive rows DEAD (``created`` = -1);
dead rows are skipped everywhere and compacted away once they are a quarter of the archive (amortised O(1) per
re-activated surfel). ``num_surfels`` counts the live surfels (``len`` counts rows, dead ones included).
"""

from __future__ import annotations

import numpy as np
import torch

NUM_FLOAT = 11
POS, NRM, COL, RAD, CONF = slice(0, 3), slice(3, 6), slice(6, 9), 9, 10


class SurfelMap:
    def __init__(self, device: str | torch.device = "cpu", capacity: int = 65536):
        self.device = torch.device(device)
        cap = max(int(capacity), 1)
        self._n = 0
        self._f = torch.zeros((cap, NUM_FLOAT), dtype=torch.float32, device=self.device)
        self._i = torch.zeros((cap, 2), dtype=torch.int64, device=self.device)
        self._acc: torch.Tensor | None = None
        self._split = 0  # rows [0, split): the archive (inactive surfels)
        self._dead = 0  # dead rows in the archive (re-activated copies live in the working set)
        self._b_start = np.zeros(0, np.int64)  # archive batches: row ranges [start, end) ...
        self._b_end = np.zeros(0, np.int64)
        self._b_lo = np.zeros((0, 3), np.float32)  # ... and the bounding boxes of their positions (map frame)
        self._b_hi = np.zeros((0, 3), np.float32)

    def __len__(self) -> int:
        return self._n

    @property
    def num_surfels(self) -> int:
        """Live surfels (archive + working set, without the dead archive rows)."""
        return self._n - self._dead

    @property
    def active_start(self) -> int:
        """First row of the working set (rows before it are the archive)."""
        return self._split

    @property
    def num_active(self) -> int:
        return self._n - self._split

    @property
    def num_batches(self) -> int:
        return int(len(self._b_start))

    def batches(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The archive's batches (copies): row ranges [start, end) and their boxes' lower / upper corners (map
        frame), as ``archive_rows`` searches them."""
        return self._b_start.copy(), self._b_end.copy(), self._b_lo.copy(), self._b_hi.copy()

    def live_mask(self) -> torch.Tensor:
        """(N,) bool: rows that are not dead."""
        return self._i[: self._n, 1] >= 0

    @property
    def capacity(self) -> int:
        return int(self._f.shape[0])

    # --- views of the live surfels (in-place changes update the map) ---
    @property
    def attrs(self) -> torch.Tensor:
        """(11, N) float32 rows: x y z nx ny nz r g b (0..255) radius confidence."""
        return self._f[: self._n].T

    @property
    def frames(self) -> torch.Tensor:
        """(2, N) int64 rows: timestamp (frame of the last update), created (frame of creation)."""
        return self._i[: self._n].T

    @property
    def positions(self) -> torch.Tensor:
        return self._f[: self._n, POS].T

    @property
    def normals(self) -> torch.Tensor:
        return self._f[: self._n, NRM].T

    @property
    def colors(self) -> torch.Tensor:
        return self._f[: self._n, COL].T

    @property
    def radius(self) -> torch.Tensor:
        return self._f[: self._n, RAD]

    @property
    def confidence(self) -> torch.Tensor:
        return self._f[: self._n, CONF]

    @property
    def timestamp(self) -> torch.Tensor:
        return self._i[: self._n, 0]

    @property
    def created(self) -> torch.Tensor:
        return self._i[: self._n, 1]

    def rows_where(self, keep: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
        """Copies of the rows where ``keep`` ((N,) bool) holds, as stored: (K, 11) float32 attributes (x y z nx ny
        nz r g b radius confidence) and (K, 2) int64 frames (timestamp, created). One gather of contiguous rows
        (a boolean index of each strided field view costs ~20x more on a map of 10^5 surfels)."""
        return self._f[: self._n][keep].cpu().numpy(), self._i[: self._n][keep].cpu().numpy()

    def _grow(self, needed: int) -> None:
        cap = self.capacity
        if needed <= cap:
            return
        while cap < needed:
            cap *= 2
        f = torch.zeros((cap, NUM_FLOAT), dtype=torch.float32, device=self.device)
        i = torch.zeros((cap, 2), dtype=torch.int64, device=self.device)
        f[: self._n] = self._f[: self._n]
        i[: self._n] = self._i[: self._n]
        self._f, self._i = f, i

    def append(self, attrs: torch.Tensor, frames: torch.Tensor) -> torch.Tensor:
        """Append surfels given as (11, M) attributes and (2, M) frame indices; returns their indices."""
        m = int(attrs.shape[1])
        if attrs.shape != (NUM_FLOAT, m) or frames.shape != (2, m):
            raise ValueError(f"append needs ({NUM_FLOAT},M) attrs and (2,M) frames")
        start = self._n
        self._grow(start + m)
        self._f[start : start + m] = attrs.T
        self._i[start : start + m] = frames.T
        self._n = start + m
        return torch.arange(start, start + m, device=self.device)

    def reserve(self, extra: int) -> None:
        """Make room for ``extra`` more surfels without reallocating (capacity doubles as needed)."""
        self._grow(self._n + int(extra))

    def storage(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The whole (capacity, 11) float32 and (capacity, 2) int64 storage (one surfel per row), for in-place
        kernels; rows from len(self) on are free. After writing k new rows there, call ``set_length(len(self)+k)``."""
        return self._f, self._i

    def set_length(self, n: int) -> None:
        if not 0 <= n <= self.capacity:
            raise ValueError(f"length {n} outside 0..{self.capacity}")
        self._n = int(n)

    def keep(self, mask: torch.Tensor) -> None:
        """Keep only the surfels where ``mask`` (bool, len N), in their order."""
        idx = torch.nonzero(mask.to(self.device)).squeeze(1)
        m = int(idx.numel())
        if m != self._n:
            self._f[:m] = self._f[: self._n].index_select(0, idx)
            self._i[:m] = self._i[: self._n].index_select(0, idx)
            self._n = m

    def gather(self, index: torch.Tensor) -> torch.Tensor:
        """(11, K) attributes of surfels ``index`` (K,) int64, all >= 0."""
        return self._f.index_select(0, index).T

    def scatter(self, index: torch.Tensor, attrs: torch.Tensor, frame: int) -> None:
        """Overwrite the attributes of surfels ``index`` (unique) and stamp them with ``frame``."""
        self._f.index_copy_(0, index, attrs.T)
        self._i[:, 0].index_fill_(0, index, frame)

    def scratch(self) -> torch.Tensor:
        """A zeroed (11, capacity) accumulator (a transposed view); callers must re-zero the columns they touch."""
        if self._acc is None or self._acc.shape[0] < self.capacity:
            self._acc = torch.zeros((self.capacity, NUM_FLOAT), dtype=torch.float32, device=self.device)
        return self._acc.T

    def clear(self) -> None:
        self._n = 0
        self._split = self._dead = 0
        self._b_start, self._b_end = np.zeros(0, np.int64), np.zeros(0, np.int64)
        self._b_lo, self._b_hi = np.zeros((0, 3), np.float32), np.zeros((0, 3), np.float32)

    # --- active / inactive window ---
    def window_pass(
        self,
        frame: int,
        confidence_stable: float,
        unstable_window: int,
        active_window: int,
        max_batch: int = 4096,
        partition=None,
    ) -> tuple[int, int]:
        """One pass over the working set: drop the unstable surfels older than ``unstable_window`` frames (since
        creation) and those without confidence left (as ``association.remove_unstable``), and move those not
        updated for more than ``active_window`` frames to the archive (order kept within both parts).
        ``partition``: the pass itself, (f, fi, start, n, frame, confidence_stable, unstable_window,
        active_window) -> (archived, kept, lo, hi) in place on the store, or None when nothing changes
        (``torch_window_partition``, the default, or lapnav.fusion.kernels.CompiledKernels's numba loop).
        Returns (removed, archived)."""
        a, n = self._split, self._n
        if n == a:
            return 0, 0
        partition = torch_window_partition if partition is None else partition
        done = partition(self._f, self._i, a, n, frame, confidence_stable, unstable_window, active_window)
        if done is None:  # nothing to drop or archive
            return 0, 0
        n_old, m, lo, hi = done
        self._n = a + m
        self._add_batch(a, n_old, lo, hi, max_batch)
        return n - a - m, n_old

    def _add_batch(self, a: int, n_old: int, lo, hi, max_batch: int) -> None:
        """Rows [a, a + n_old) (box lo..hi) join the archive: the last batch grows while it stays small, else a
        new batch; the archive is compacted once a quarter of it is dead."""
        if n_old:
            self._split = a + n_old
            k = len(self._b_start)
            if k and self._b_end[-1] == a and self._b_end[-1] - self._b_start[-1] + n_old <= max_batch:
                self._b_end[-1] = self._split  # extend the last (small) batch
                self._b_lo[-1] = np.minimum(self._b_lo[-1], lo)
                self._b_hi[-1] = np.maximum(self._b_hi[-1], hi)
            else:
                self._b_start = np.append(self._b_start, a)
                self._b_end = np.append(self._b_end, self._split)
                self._b_lo = np.vstack([self._b_lo, np.asarray(lo, np.float32)[None]])
                self._b_hi = np.vstack([self._b_hi, np.asarray(hi, np.float32)[None]])
        if self._dead > max(self._split // 4, 4096):
            self.compact_archive(max_batch)

    def transform_batches(self, T: np.ndarray) -> None:
        """The archive batches' boxes after every surfel moved by the rigid transform ``T`` (the box of each
        moved box's corners: it still holds its surfels; lapnav.fusion.segments.transform_surfels)."""
        if not len(self._b_start):
            return
        T = np.asarray(T, np.float64)
        lo, hi = self._b_lo.astype(np.float64), self._b_hi.astype(np.float64)
        corners = np.stack([np.where(np.array(c)[None], hi, lo) for c in np.ndindex(2, 2, 2)], 1)  # (B,8,3)
        moved = corners @ T[:3, :3].T + T[:3, 3]
        self._b_lo = moved.min(1).astype(np.float32)
        self._b_hi = moved.max(1).astype(np.float32)

    def archive_rows(self, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        """(K,) int64 archive rows (dead ones included) of the batches whose box meets [lo, hi] (map frame)."""
        if not len(self._b_start):
            return np.zeros(0, np.int64)
        hit = np.all((self._b_lo <= np.asarray(hi)[None]) & (self._b_hi >= np.asarray(lo)[None]), axis=1)
        if not hit.any():
            return np.zeros(0, np.int64)
        return np.concatenate([np.arange(s, e) for s, e in zip(self._b_start[hit], self._b_end[hit])])

    def reactivate(self, rows: np.ndarray, frame: int) -> torch.Tensor:
        """Move archived surfels ``rows`` (unique, live, < active_start) to the working set: appended as copies
        stamped with ``frame`` (created kept), their archive rows marked dead. Returns their new indices."""
        idx = torch.as_tensor(np.asarray(rows, np.int64), device=self.device)
        m = int(idx.numel())
        if m == 0:
            return idx
        start = self._n
        self._grow(start + m)
        self._f[start : start + m] = self._f.index_select(0, idx)
        fr = self._i.index_select(0, idx)
        fr[:, 0] = int(frame)
        self._i[start : start + m] = fr
        self._i[idx, 1] = -1
        self._n = start + m
        self._dead += m
        return torch.arange(start, start + m, device=self.device)

    def compact_archive(self, max_batch: int = 4096) -> None:
        """Remove the dead archive rows (the working set moves down with them) and merge consecutive small
        batches; O(map), run when the dead rows are a quarter of the archive."""
        a = self._split
        alive = (self._i[:a, 1] >= 0).cpu().numpy()
        keep = torch.as_tensor(np.nonzero(alive)[0], device=self.device)
        m = int(keep.numel())
        n_work = self._n - a
        self._f[:m] = self._f[:a].index_select(0, keep)
        self._i[:m] = self._i[:a].index_select(0, keep)
        if n_work:
            self._f[m : m + n_work] = self._f[a : self._n].clone()
            self._i[m : m + n_work] = self._i[a : self._n].clone()
        cum = np.concatenate([[0], np.cumsum(alive)])
        starts, ends = cum[self._b_start], cum[self._b_end]
        bs, be, bl, bh = [], [], [], []
        for s, e, lo, hi in zip(starts, ends, self._b_lo, self._b_hi):
            if e <= s:
                continue
            if be and be[-1] == s and e - bs[-1] <= max_batch:
                be[-1] = e
                bl[-1] = np.minimum(bl[-1], lo)
                bh[-1] = np.maximum(bh[-1], hi)
            else:
                bs.append(s)
                be.append(e)
                bl.append(lo.copy())
                bh.append(hi.copy())
        self._b_start, self._b_end = np.asarray(bs, np.int64), np.asarray(be, np.int64)
        self._b_lo = np.asarray(bl, np.float32).reshape(-1, 3)
        self._b_hi = np.asarray(bh, np.float32).reshape(-1, 3)
        self._split, self._n, self._dead = m, m + n_work, 0


def torch_window_partition(f, fi, start, n, frame, confidence_stable, unstable_window, active_window):
    """``SurfelMap.window_pass``'s partition as torch ops on the store tensors ``f`` (cap, 11), ``fi`` (cap, 2):
    rows ``start..n-1`` become the archived ones (stable order) followed by the kept ones, the dropped ones are
    gone. Returns (archived, kept in all, lo, hi) with the archived positions' box (None when none), or None
    when no row is dropped or archived."""
    fw, iw = f[start:n], fi[start:n]
    conf, ts, cr = fw[:, CONF], iw[:, 0], iw[:, 1]
    drop = ((conf < confidence_stable) & (frame - cr > unstable_window)) | ~(conf > 0)
    old = ~drop & (frame - ts > active_window)
    n_old = int(old.sum())
    if n_old == 0 and not bool(drop.any()):
        return None
    order = torch.cat([torch.nonzero(old).squeeze(1), torch.nonzero(~drop & ~old).squeeze(1)])
    m = int(order.numel())
    f[start : start + m] = fw.index_select(0, order)
    fi[start : start + m] = iw.index_select(0, order)
    if not n_old:
        return 0, m, None, None
    p = f[start : start + n_old, POS]
    lo = p.min(0).values.cpu().numpy().astype(np.float32)
    hi = p.max(0).values.cpu().numpy().astype(np.float32)
    return n_old, m, lo, hi
