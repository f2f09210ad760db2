"""cedm's histogram metrics against scipy and hand-computed cases (`cedm metrics`)."""

import json
import os
import subprocess

import numpy as np
import pytest
from scipy.stats import wasserstein_distance

CEDM = os.environ.get("CEDM_BIN")
pytestmark = pytest.mark.skipif(not CEDM, reason="CEDM_BIN (the built cedm binary) is not set; run via make test")


def metrics(p, q, width):
    r = subprocess.run(
        [
            CEDM,
            "metrics",
            "--p",
            ",".join(repr(float(v)) for v in p),
            "--q",
            ",".join(repr(float(v)) for v in q),
            "--width",
            repr(float(width)),
            "--json",
        ],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


def test_w1_tv_kl_match_scipy_and_numpy_on_random_histograms():
    rng = np.random.default_rng(0)
    for _ in range(25):
        n = int(rng.integers(2, 40))
        lo, width = rng.normal(0, 3), rng.uniform(0.01, 2)
        centres = lo + width * (np.arange(n) + 0.5)
        p = rng.integers(0, 50, n).astype(float) * (rng.random(n) < 0.7)
        q = rng.random(n) ** 3
        p[int(rng.integers(n))] += 1  # never all zero
        got = metrics(p, q, width)
        pn, qn = p / p.sum(), q / q.sum()
        assert got["w1"] == pytest.approx(wasserstein_distance(centres, centres, pn, qn), rel=1e-9, abs=1e-12)
        assert got["tv"] == pytest.approx(0.5 * np.abs(pn - qn).sum(), rel=1e-12, abs=1e-15)
        eps = got["kl_eps"]
        ps, qs = (pn + eps) / (pn + eps).sum(), (qn + eps) / (qn + eps).sum()
        assert got["kl"] == pytest.approx(float(np.sum(ps * np.log(ps / qs))), rel=1e-9, abs=1e-12)


def test_hand_computed_cases():
    # all mass moved three bins of width 0.5
    assert metrics([1, 0, 0, 0], [0, 0, 0, 1], 0.5)["w1"] == pytest.approx(1.5, abs=1e-15)
    assert metrics([1, 0, 0, 0], [0, 0, 0, 1], 0.5)["tv"] == pytest.approx(1.0, abs=1e-15)
    same = metrics([2, 3, 5], [0.2, 0.3, 0.5], 1.0)
    assert same["w1"] == pytest.approx(0, abs=1e-15) and same["kl"] == pytest.approx(0, abs=1e-12)
    # counts whose sum overflows a double are the same histogram as [1, 1]
    huge = metrics([1e308, 1e308], [1, 1], 1.0)
    assert huge["w1"] == 0 and huge["tv"] == 0


@pytest.mark.parametrize(
    "args",
    [
        ["--p", "1,2", "--q", "1"],
        ["--p", "1,-2", "--q", "1,1"],
        ["--p", "0,0", "--q", "1,1"],
        ["--p", "1,1", "--q", "1,1", "--width", "0"],
    ],
)
def test_bad_histograms_are_refused(args):
    r = subprocess.run([CEDM, "metrics", *args], capture_output=True, text=True)
    assert r.returncode != 0 and "error:" in r.stderr and "panicked" not in r.stderr
