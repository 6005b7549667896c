"""Focus as a distribution over bins: the two-hot target and the expectation.

A regression head trained with a Huber loss commits to one focus, like a
median; with an MSE loss it hedges towards zero on the frames whose sign is
ambiguous, but the squared error gives the sign little gradient where it
matters. A head that outputs a probability for each of a set of focus bins
is trained by cross-entropy, which rewards putting probability on the right
sign however far apart the two signs' focus values are, and its expectation
is the posterior mean (the estimator that minimises the squared error).

The target of a label between two bin centres is the "two-hot" vector (the
two neighbours weighted by proximity), so its expectation is the label
itself and the head loses no resolution to the bin width.
"""

from __future__ import annotations

import torch
from torch import Tensor


def bin_centres(lo: float, hi: float, n_bins: int) -> Tensor:
    """``n_bins`` equally spaced centres from ``lo`` to ``hi`` inclusive (any unit)."""
    if not lo < hi:
        raise ValueError(f"bin range must increase, got {lo} .. {hi}")
    if n_bins < 2:
        raise ValueError(f"need at least 2 bins, got {n_bins}")
    return torch.linspace(lo, hi, n_bins, dtype=torch.float32)


def two_hot(values: Tensor, centres: Tensor) -> Tensor:
    """``(n, n_bins)`` probabilities whose expectation over ``centres`` is ``values``.

    Parameters
    ----------
    values
        ``(n,)`` labels, in the unit of ``centres``; clipped to their range.
    centres
        ``(n_bins,)`` increasing, equally spaced bin centres.
    """
    n_bins = centres.numel()
    step = centres[1] - centres[0]
    # fractional bin index; clipping it clips the label to the centres' range
    pos = ((values - centres[0]) / step).clamp(0, n_bins - 1)
    lower = pos.floor().clamp(max=n_bins - 2)
    upper_weight = pos - lower
    out = torch.zeros(values.shape[0], n_bins, dtype=centres.dtype, device=values.device)
    rows = torch.arange(values.shape[0], device=values.device)
    idx = lower.long()
    out[rows, idx] = 1.0 - upper_weight
    out[rows, idx + 1] = upper_weight
    return out


def moments(logits: Tensor, centres: Tensor) -> Tensor:
    """``(n, 2)`` mean and standard deviation of the softmax of ``(n, n_bins)`` logits.

    Column 0 is the estimate (the posterior mean), column 1 the head's own
    uncertainty: wide where the frame leaves the focus, or its sign,
    ambiguous. One softmax serves both, as the exported graph runs per frame.
    """
    probs = torch.softmax(logits, dim=1)
    mean = probs @ centres.unsqueeze(1)
    # centred, not E[c^2] - E[c]^2: no cancellation in float32 for a narrow posterior
    sd = (probs * (centres.unsqueeze(0) - mean) ** 2).sum(dim=1, keepdim=True).sqrt()
    return torch.cat([mean, sd], dim=1)


def two_hot_cross_entropy(logits: Tensor, values: Tensor, centres: Tensor) -> Tensor:
    """Mean cross-entropy of ``(n, n_bins)`` logits against the two-hot ``values``."""
    return torch.nn.functional.cross_entropy(logits, two_hot(values, centres))
