"""torch's intra-op thread count for the length of a block (the caller's count restored after it).

On a shared 2-core CPU, small products and per-frame tensor work run faster on one thread than on a pool that
contends with the other processes of the graph; callers set it around their hot step only."""

from __future__ import annotations

from contextlib import contextmanager

import torch


@contextmanager
def torch_threads(n: int):
    """Run the block with ``n`` torch intra-op threads (n <= 0: leave the count as it is)."""
    before = torch.get_num_threads()
    if n > 0 and n != before:
        torch.set_num_threads(n)
    try:
        yield
    finally:
        if torch.get_num_threads() != before:
            torch.set_num_threads(before)
