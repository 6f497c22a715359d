"""twin/fast_tanh.hpp (exo_tanh, for the compiled loops' friction laws) equals tanh to
libm's accuracy on every branch: compiled here into a small program with the project's
compiler and flags, its values compared with numpy's tanh, the 80-bit long-double tanh and
exact values."""

from __future__ import annotations

import subprocess
from pathlib import Path

import numpy as np
from _cpp_probe import compile_probe

PROGRAM = r"""
#include "fast_tanh.hpp"
#include <cstdio>
int main() {
  double x;
  while (std::scanf("%lf", &x) == 1) std::printf("%.17g\n", exo_tanh(x));
}
"""


def test_exo_tanh_equals_tanh_on_every_branch(tmp_path: Path):
    binary = compile_probe(PROGRAM, tmp_path, "probe")
    rng = np.random.default_rng(7)
    x = np.concatenate(
        [
            rng.uniform(-0.625, 0.625, 2000),  # rational branch
            rng.uniform(-1e-6, 1e-6, 500),  # … on tiny arguments
            rng.uniform(0.625, 19.5, 4000) * rng.choice([-1.0, 1.0], 4000),  # exp branch
            [0.0, -0.0, 0.625, -0.625, 19.5, -19.5, 19.06, 40.0, -1e3, 1e300, 5e-324],
        ]
    )
    text = "\n".join(repr(float(v)) for v in x)
    run = subprocess.run([str(binary)], input=text, capture_output=True, text=True, check=True)
    got = np.array([float(line) for line in run.stdout.split()])
    expected = np.tanh(x)
    assert len(got) == len(x)
    # ≤ 2 ulp of the result (libm's and numpy's own tanh are within ~1 ulp)
    np.testing.assert_allclose(got, expected, rtol=4.5e-16, atol=0.0)
    assert np.all(np.abs(got) <= 1.0) and np.all(np.sign(got) == np.sign(expected))
    assert got[-4] == 1.0 and got[-3] == -1.0 and got[-2] == 1.0  # saturated exactly
    assert np.signbit(got[len(x) - 10])  # tanh(−0) = −0
    # the rational branch (Cephes' tanh.c) within 1 ulp of the 80-bit reference, on tiny
    # arguments as well (x³ terms far below x's last bit)
    small = np.abs(x) < 0.625
    reference = np.tanh(x[small].astype(np.longdouble))
    ulp = np.spacing(np.abs(reference.astype(float)))
    error = np.abs(got[small].astype(np.longdouble) - reference) / ulp
    assert float(error.max()) <= 1.0
