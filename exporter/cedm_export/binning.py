"""CDT's binning and distribution-to-go rows (frt03/generalized_dt), reproduced bit for bit.

numpy 1.x (the references' pin) makes float64 linspace edges from float32 ends; numpy 2 would make
float32 ones (NEP 50), so the float64 form is written out here rather than left to np.linspace.
"""

import numpy as np

from .errors import CedmError


def edges_from_range(r_min, r_max, n_bins):
    a, b = float(np.float32(r_min)), float(np.float32(r_max))
    if not b > a:
        raise CedmError(
            f"the feature is constant over the dataset (min = max = {a}); it cannot be binned. "
            "Choose another --feature-index."
        )
    step = (b - a) / n_bins
    edges = np.arange(0, n_bins + 1, dtype=np.float64) * step + a
    edges[-1] = b
    return edges


def one_hot(x, edges):
    lo, hi = np.float32(edges[0]), np.float32(edges[-1])
    counts, _ = np.histogram(np.clip(np.float32(x), lo, hi), bins=edges)
    return counts


def dist_to_go_rows(modality, edges, mode="cdt", gamma=1.0):
    """Rows (T, B) float64. 'cdt' runs the reference loop verbatim, in-place aliasing included
    (row 0 normalised, later rows raw future counts); 'normalized' makes every row sum to 1."""
    n_bins = len(edges) - 1
    if mode == "cdt":
        dist = np.zeros(n_bins)
        S = 0
        out = []
        for x in reversed(modality):
            oh = one_hot(x, edges)
            S *= gamma
            dist *= S  # in place on the array appended last iteration: the reference quirk
            dist = oh + dist
            dist /= dist.sum()
            S += 1
            out.append(dist)
        return np.concatenate(list(reversed(out))).reshape(len(modality), n_bins)
    if mode == "normalized":
        counts = np.zeros(n_bins)
        rows = np.zeros((len(modality), n_bins))
        for t in range(len(modality) - 1, -1, -1):
            counts = counts + one_hot(modality[t], edges)
            rows[t] = counts / counts.sum()
        return rows
    raise CedmError(f"unknown --hist-mode {mode!r}; use cdt or normalized")


def target_histogram(modality, edges):
    lo, hi = np.float32(edges[0]), np.float32(edges[-1])
    h, _ = np.histogram(np.clip(np.asarray(modality, dtype=np.float32), lo, hi), bins=edges)
    return h / (h.sum() + 1e-12)
