"""The surfel map: an unordered structure-of-arrays store with growing capacity (paper Sec. II-C).

Every surfel has a position v and normal n (map frame), colour, radius r, confidence c, the frame index of its
last update (``timestamp``) and of its creation (``created``). Arrays live on one torch device; capacity doubles
when full so appending is amortised O(1) and no per-frame reallocation happens.
"""
from __future__ import annotations

import torch

FIELDS = {  # name: (trailing shape, dtype)
    "positions": ((3,), torch.float32),
    "normals": ((3,), torch.float32),
    "colors": ((3,), torch.float32),      # RGB 0..255 (kept as float so averages are exact)
    "radius": ((), torch.float32),
    "confidence": ((), torch.float32),
    "timestamp": ((), torch.int64),       # frame index of the last update
    "created": ((), torch.int64),         # frame index of creation
}


class SurfelMap:
    def __init__(self, device: str | torch.device = "cpu", capacity: int = 65536):
        self.device = torch.device(device)
        self._n = 0
        self._cap = 0
        self._data: dict[str, torch.Tensor] = {}
        self._grow(max(int(capacity), 1))

    def __len__(self) -> int:
        return self._n

    @property
    def capacity(self) -> int:
        return self._cap

    def _grow(self, needed: int) -> None:
        cap = max(self._cap, 1)
        while cap < needed:
            cap *= 2
        if cap == self._cap:
            return
        for name, (shape, dtype) in FIELDS.items():
            new = torch.zeros((cap, *shape), dtype=dtype, device=self.device)
            if self._n:
                new[:self._n] = self._data[name][:self._n]
            self._data[name] = new
        self._cap = cap

    def __getattr__(self, name: str) -> torch.Tensor:
        if name in FIELDS:
            return self.__dict__["_data"][name][:self.__dict__["_n"]]
        raise AttributeError(name)

    def append(self, **values: torch.Tensor) -> torch.Tensor:
        """Append surfels (every field given, first dims equal); returns the indices of the new surfels."""
        missing = set(FIELDS) - set(values)
        if missing:
            raise ValueError(f"append needs every field, missing {sorted(missing)}")
        m = int(values["positions"].shape[0])
        start = self._n
        self._grow(start + m)
        for name, (shape, dtype) in FIELDS.items():
            self._data[name][start:start + m] = values[name].to(self.device, dtype)
        self._n = start + m
        return torch.arange(start, start + m, device=self.device)

    def keep(self, mask: torch.Tensor) -> torch.Tensor:
        """Keep only surfels where ``mask`` (bool, len N); returns old->new index map (-1 = removed)."""
        mask = mask.to(self.device)
        remap = torch.full((self._n,), -1, dtype=torch.int64, device=self.device)
        idx = torch.nonzero(mask).squeeze(1)
        m = int(idx.numel())
        remap[idx] = torch.arange(m, device=self.device)
        if m != self._n:
            for name in FIELDS:
                self._data[name][:m] = self._data[name][idx]
            self._n = m
        return remap

    def clear(self) -> None:
        self._n = 0
