"""`ViewEmbeddingCache`: each view's token merge computed once per greedy evaluation call."""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from policy.env import NavEnv
from policy.features import device_of
from policy.variants import Policy


class ViewEmbeddingCache:
    """`GASAPolicy.merge_views` of each store row seen so far, for greedy evaluation.

    The token merge reads only the view, so with fixed weights in eval mode (no feature dropout) it is a function
    of the row. A cache is valid for one model, env (blind or not) and dtype, the rows being its only key:
    `policy.predict.predict` keeps one per call. A merge costs 100 MFLOPs per view at XL width, and an
    evaluation meets each view several times (the same viewpoints recur across episodes, and within one when
    the agent comes back); a hit also skips the store read of the view's [32, d] latents. The table is [n, H] in
    the merge's dtype: 3 KB per view at H = 768, 119 MB if all 38,794 R2R candidate views were met.
    """

    def __init__(self) -> None:
        self._slot: dict[int, int] = {}
        self._table: Tensor | None = None  # grown by doubling: appending by concatenation would be quadratic

    def __len__(self) -> int:
        return len(self._slot)

    def merged(self, model: Policy, env: NavEnv, rows: np.ndarray, dtype: torch.dtype) -> Tensor:
        """[len(rows), H]: the merged embedding of each store row, computing only rows not seen before."""
        if model.training:
            raise ValueError("ViewEmbeddingCache: the model is in training mode (feature dropout is random)")
        keys = [int(r) for r in rows]
        missing = [r for r in dict.fromkeys(keys) if r not in self._slot]
        if missing or self._table is None:  # an empty first call still makes the table (the merge's dtype)
            latents = torch.from_numpy(env.view_latents(np.asarray(missing, np.int64)))
            new = model.merge_views(latents.to(device_of(model), dtype))
            n, need = len(self._slot), len(self._slot) + len(missing)
            if self._table is None or need > len(self._table):
                table = new.new_empty(max(2 * need, 256), new.shape[1])
                if self._table is not None:
                    table[:n] = self._table[:n]
                self._table = table
            self._table[n:need] = new
            self._slot.update((r, n + i) for i, r in enumerate(missing))
        return self._table[torch.tensor([self._slot[r] for r in keys], dtype=torch.long, device=self._table.device)]
