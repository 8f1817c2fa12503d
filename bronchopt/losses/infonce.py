"""The contrastive loss of the Broncho Encoder's fine-tuning (paper Sec. 2.2), and its retrieval metric,
as pure functions of embeddings."""

from __future__ import annotations

import torch
import torch.nn.functional as F

__all__ = ["info_nce", "retrieval_accuracy"]


def info_nce(a: torch.Tensor, b: torch.Tensor, temperature: float) -> torch.Tensor:
    """Symmetric InfoNCE between matched rows (a_i with b_i).

    Args:
        a, b: (N, P) embeddings (any scale; they are L2-normalised here), row i of a matches row i of b.
        temperature: T > 0.
    Returns:
        Scalar, float32 or wider: `½ [CE(S, I) + CE(Sᵀ, I)]` with `S_ij = cos(a_i, b_j) / T`, i.e. the
        mean over rows of `-log softmax(S)_ii`, both ways. Between 0 (perfect, low T) and, for
        embeddings that tell nothing apart, log N.
    """
    if a.ndim != 2 or a.shape != b.shape:
        raise ValueError(f"a and b must both be (N, P), got {tuple(a.shape)} and {tuple(b.shape)}")
    dtype = torch.promote_types(a.dtype, torch.float32)
    a = F.normalize(a.to(dtype), dim=1)
    b = F.normalize(b.to(dtype), dim=1)
    logits = a @ b.T / temperature
    target = torch.arange(a.shape[0], device=a.device)
    return 0.5 * (F.cross_entropy(logits, target) + F.cross_entropy(logits.T, target))


@torch.no_grad()
def retrieval_accuracy(a: torch.Tensor, b: torch.Tensor) -> float:
    """a, b: (N, P) -> fraction of rows whose most similar row (cosine) on the other side is their match,
    mean of a -> b and b -> a."""
    s = F.normalize(a.float(), dim=1) @ F.normalize(b.float(), dim=1).T
    target = torch.arange(a.shape[0], device=a.device)
    return 0.5 * float((s.argmax(1) == target).float().mean() + (s.argmax(0) == target).float().mean())
