"""Small building blocks, written with export-friendly ops (no in-place masking, no data-dependent shapes)."""

from __future__ import annotations

import torch
from torch import nn

# A large finite negative: masked max-pools and attention stay NaN-free even when every entry is masked.
NEG_LARGE = -1e4


class MLP(nn.Module):
    """Linear -> LayerNorm -> ReLU blocks, then a final Linear."""

    def __init__(self, in_dim: int, hidden_dim: int, out_dim: int, num_layers: int = 2):
        super().__init__()
        layers: list[nn.Module] = []
        dim = in_dim
        for _ in range(num_layers - 1):
            layers += [nn.Linear(dim, hidden_dim), nn.LayerNorm(hidden_dim), nn.ReLU()]
            dim = hidden_dim
        layers.append(nn.Linear(dim, out_dim))
        self.net = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


def masked_max(x: torch.Tensor, mask: torch.Tensor, dim: int) -> torch.Tensor:
    """Max over ``dim`` of the entries where ``mask``; all-masked rows give 0."""
    mask = mask.unsqueeze(-1)
    filled = torch.where(mask, x, torch.full_like(x, NEG_LARGE))
    pooled = filled.amax(dim=dim)
    return torch.where(mask.any(dim=dim), pooled, torch.zeros_like(pooled))


class PolylineSubgraph(nn.Module):
    """VectorNet's polyline subgraph: per-vector MLP, max-pool, concatenation, repeated; then a final max-pool."""

    #: The ONNX export traces :meth:`_forward_split` (False: the padded form, for ``bench_inference.py``'s lever).
    export_split = True

    def __init__(self, in_dim: int, hidden_dim: int, num_layers: int = 3):
        super().__init__()
        self.layers = nn.ModuleList()
        dim = in_dim
        for _ in range(num_layers):
            self.layers.append(
                nn.Sequential(nn.Linear(dim, hidden_dim // 2), nn.LayerNorm(hidden_dim // 2), nn.ReLU())
            )
            dim = hidden_dim
        self.out = nn.Linear(hidden_dim, hidden_dim)

    def forward(self, vectors: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """(..., N, F) vectors with (..., N) mask -> (..., hidden_dim) polyline features."""
        if torch.onnx.is_in_onnx_export() and self.export_split:
            return self._forward_split(vectors, mask)
        if vectors.device.type == "cpu" and not torch.jit.is_tracing():
            return self._forward_packed(vectors, mask)
        return self._forward_padded(vectors, mask)

    def _forward_padded(self, vectors: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        x = vectors
        for layer in self.layers:
            encoded = layer(x)
            pooled = masked_max(encoded, mask, dim=-2)
            x = torch.cat([encoded, pooled.unsqueeze(-2).expand_as(encoded)], dim=-1)
        return self.out(masked_max(x, mask, dim=-2))

    def _forward_split(self, vectors: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """:meth:`_forward_padded` (the same function) as the ONNX export traces it, with each layer's linear split.

        A layer after the first reads ``[encoded, pooled]``, the pooled half repeated over the polyline's points, so
        its linear is ``encoded W_e + (pooled W_p + b)``: the pooled half is multiplied once per polyline, not once
        per point, and neither the concatenation nor the repeat is made. The last max-pool of
        ``[encoded, pooled]`` is ``[pooled, pooled]`` (as in :meth:`_forward_packed`): a polyline's maximum of its
        own maximum, and 0 and 0 for an empty polyline. The same values up to the order of the linear's sums.
        """
        half = self.layers[0][0].out_features  # a Python int: the weights' slices fold into constants
        x, per_polyline = vectors, None
        for i, layer in enumerate(self.layers):
            linear, rest = layer[0], layer[1:]
            if per_polyline is None:
                encoded = rest(linear(x))
            else:
                encoded = rest(torch.nn.functional.linear(x, linear.weight[:, :half]) + per_polyline)
            pooled = masked_max(encoded, mask, dim=-2)
            if i + 1 < len(self.layers):
                following = self.layers[i + 1][0]
                per_polyline = torch.nn.functional.linear(pooled, following.weight[:, half:], following.bias)[..., None, :]
            x = encoded
        return self.out(torch.cat([pooled, pooled], dim=-1))

    def _forward_packed(self, vectors: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """:meth:`forward` on the valid vectors only (the same function), for CPUs.

        Most of a padded batch is padding (about 3 in 4 map points in the demo's batches), and a CPU pays for every
        row it computes, so the MLPs run on the valid rows and the max-pools are per-polyline segment maxima. The
        packing has a data-dependent size (a host sync on a GPU, and not an export-friendly graph), so GPUs and ONNX
        export run the padded form above.
        """
        *lead, num_vectors, features = vectors.shape
        flat_mask = mask.reshape(-1)
        rows = flat_mask.nonzero().squeeze(1)  # (V,) the valid vectors
        polyline = rows // num_vectors  # (V,) which polyline each belongs to
        num_polylines = flat_mask.numel() // num_vectors
        x = vectors.reshape(-1, features).index_select(0, rows)
        for i, layer in enumerate(self.layers):
            encoded = layer(x)
            pooled = segment_max(encoded, polyline, num_polylines)
            if i + 1 < len(self.layers):
                x = torch.cat([encoded, pooled.index_select(0, polyline)], dim=-1)
        # The last [encoded, pooled] pools to [pooled, pooled]: its max over a polyline is known already.
        return self.out(torch.cat([pooled, pooled], dim=-1)).reshape(*lead, -1)


def segment_max(values: torch.Tensor, segment: torch.Tensor, num_segments: int) -> torch.Tensor:
    """(V, D) rows -> (num_segments, D) the maximum over each segment's rows (``segment`` (V,)); empty ones give 0.

    A gather of each maximum's row, so the backward pass is one scatter-add (``scatter_reduce``'s own backward
    costs several times its forward); within a tie the gradient goes to one row, as ``torch.max``'s does.
    """
    num_rows, dim = values.shape
    with torch.no_grad():
        index = segment[:, None].expand(-1, dim)
        peak = values.new_zeros(num_segments, dim).scatter_reduce(0, index, values, "amax", include_self=False)
        rows = torch.arange(num_rows, device=values.device)[:, None].expand(-1, dim)
        candidates = torch.where(values == peak.index_select(0, segment), rows, num_rows)
        # Row num_rows (the zero row appended below) stands for an empty segment.
        winner = torch.full_like(peak, num_rows, dtype=torch.long).scatter_reduce(0, index, candidates, "amin")
    return torch.cat([values, values.new_zeros(1, dim)]).gather(0, winner)


class AttentionBlock(nn.Module):
    """Pre-norm multi-head self-attention plus a feed-forward layer, with a key padding mask."""

    def __init__(self, dim: int, num_heads: int = 4, ff_mult: int = 2):
        super().__init__()
        if dim % num_heads:
            raise ValueError(f"hidden size {dim} is not divisible by {num_heads} heads")
        self.num_heads = num_heads
        self.norm1 = nn.LayerNorm(dim)
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)
        self.norm2 = nn.LayerNorm(dim)
        self.ff = nn.Sequential(nn.Linear(dim, ff_mult * dim), nn.ReLU(), nn.Linear(ff_mult * dim, dim))

    def forward(self, x: torch.Tensor, key_mask: torch.Tensor) -> torch.Tensor:
        """x: (B, N, D); key_mask: (B, N) True for real tokens."""
        b, n, d = x.shape
        heads = self.num_heads
        q, k, v = self.qkv(self.norm1(x)).reshape(b, n, 3, heads, d // heads).permute(2, 0, 3, 1, 4)
        scores = q @ k.transpose(-1, -2) * (d // heads) ** -0.5  # (B, H, N, N)
        bias = torch.where(key_mask, torch.zeros_like(scores[:, 0, 0]), torch.full_like(scores[:, 0, 0], NEG_LARGE))
        attended = torch.softmax(scores + bias[:, None, None, :], dim=-1) @ v
        x = x + self.proj(attended.transpose(1, 2).reshape(b, n, d))
        return x + self.ff(self.norm2(x))
