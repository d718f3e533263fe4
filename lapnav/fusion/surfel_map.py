"""The surfel map: an unordered structure-of-arrays store with growing capacity (paper Sec. II-C).

Every surfel has a position v and normal n (map frame), colour, radius r, confidence c, the frame index of its
last update (``timestamp``) and of its creation (``created``). The float attributes are stored one surfel per
row of a (capacity, 11) tensor (x y z nx ny nz r g b radius confidence) and the frame indices in a (capacity, 2)
int64 tensor, so one surfel's attributes are contiguous (random access by surfel index touches one cache line, not
eleven). The API is structure-of-arrays: ``attrs`` is the (11, N) transposed view, the named fields are its row
views ((3,N) or (N,)), gather/scatter move (11, K) columns. Capacity doubles when full: appending is amortised O(1).
"""
from __future__ import annotations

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

    def __len__(self) -> int:
        return self._n

    @property
    def capacity(self) -> int:
        return int(self._f.shape[0])

    # --- views of the live surfels (in-place changes update the map) ---
    @property
    def attrs(self) -> torch.Tensor:
        """(11, N) float32 rows: x y z nx ny nz r g b (0..255) radius confidence."""
        return self._f[:self._n].T

    @property
    def frames(self) -> torch.Tensor:
        """(2, N) int64 rows: timestamp (frame of the last update), created (frame of creation)."""
        return self._i[:self._n].T

    @property
    def positions(self) -> torch.Tensor:
        return self._f[:self._n, POS].T

    @property
    def normals(self) -> torch.Tensor:
        return self._f[:self._n, NRM].T

    @property
    def colors(self) -> torch.Tensor:
        return self._f[:self._n, COL].T

    @property
    def radius(self) -> torch.Tensor:
        return self._f[:self._n, RAD]

    @property
    def confidence(self) -> torch.Tensor:
        return self._f[:self._n, CONF]

    @property
    def timestamp(self) -> torch.Tensor:
        return self._i[:self._n, 0]

    @property
    def created(self) -> torch.Tensor:
        return self._i[:self._n, 1]

    def _grow(self, needed: int) -> None:
        cap = self.capacity
        if needed <= cap:
            return
        while cap < needed:
            cap *= 2
        f = torch.zeros((cap, NUM_FLOAT), dtype=torch.float32, device=self.device)
        i = torch.zeros((cap, 2), dtype=torch.int64, device=self.device)
        f[:self._n] = self._f[:self._n]
        i[:self._n] = self._i[:self._n]
        self._f, self._i = f, i

    def append(self, attrs: torch.Tensor, frames: torch.Tensor) -> torch.Tensor:
        """Append surfels given as (11, M) attributes and (2, M) frame indices; returns their indices."""
        m = int(attrs.shape[1])
        if attrs.shape != (NUM_FLOAT, m) or frames.shape != (2, m):
            raise ValueError(f"append needs ({NUM_FLOAT},M) attrs and (2,M) frames")
        start = self._n
        self._grow(start + m)
        self._f[start:start + m] = attrs.T
        self._i[start:start + m] = frames.T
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
            self._f[:m] = self._f[:self._n].index_select(0, idx)
            self._i[:m] = self._i[:self._n].index_select(0, idx)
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
