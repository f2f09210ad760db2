"""Write one episode of a dataset as a `cedm eval --target FILE` target (observations [T, S] and
rewards [T]), the episode chosen by its rank by return (0 = the best) or by its index.

usage: python scripts/episode_target.py DATASET OUT (--rank R | --index I) [--force]
"""

import argparse
import sys
from pathlib import Path

import numpy as np
from safetensors.numpy import load_file, save_file


def episodes(d):
    """(start, end) rows of each complete episode (ended by a terminal or a timeout)."""
    ends = np.flatnonzero(d["terminals"].astype(bool) | d["timeouts"].astype(bool))
    starts = np.r_[0, ends[:-1] + 1]
    return list(zip(starts, ends + 1, strict=True))


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("dataset")
    p.add_argument("out")
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--rank", type=int, help="the episode's rank by return, 0 the best")
    g.add_argument("--index", type=int, help="the episode's index in the file")
    p.add_argument("--force", action="store_true", help="overwrite OUT")
    a = p.parse_args()
    if Path(a.out).exists() and not a.force:
        sys.exit(f"error: {a.out} exists; add --force to overwrite it")
    d = load_file(a.dataset)
    eps = episodes(d)
    if not eps:
        sys.exit(f"error: {a.dataset} has no complete episode (no terminal or timeout)")
    rets = np.array([d["rewards"][s:e].sum() for s, e in eps])
    k = a.rank if a.rank is not None else a.index
    if not 0 <= k < len(eps):
        sys.exit(f"error: the dataset has {len(eps)} episodes; give a rank or an index of 0 to {len(eps) - 1}")
    i = int(np.argsort(-rets, kind="stable")[k]) if a.rank is not None else k
    s, e = eps[i]
    save_file(
        {"observations": d["observations"][s:e].astype(np.float32), "rewards": d["rewards"][s:e].astype(np.float32)},
        a.out,
    )
    rank = int((rets > rets[i]).sum())
    print(f"wrote {a.out}: episode {i} (rank {rank} by return), {e - s} steps, return {rets[i]:.1f}")


if __name__ == "__main__":
    main()
