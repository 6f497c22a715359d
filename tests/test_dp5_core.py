"""twin/dp5_core.hpp's step_rung and step_growth (the controller's sub-step ladder and growth,
looked up / short-cut for speed) equal the formulas of twin/integrator.py they replace:
compiled here into a small program with the project's compiler, checked on random proposals
and on every rung and its neighbours."""

from __future__ import annotations

import subprocess
from pathlib import Path

from _cpp_probe import compile_probe

PROGRAM = r"""
#include "dp5_core.hpp"
#include <cstdio>
#include <random>
using namespace exo_dp5;
double rung_formula(double h, double dt) {
  return dt * std::pow(2.0, std::floor(16.0 * std::log2(h / dt)) / 16.0);
}
double growth_formula(double err) {
  return std::min(5.0, 0.9 * std::pow(std::max(err, 1e-10), -0.25));
}
int main() {
  std::mt19937_64 random(11);
  std::uniform_real_distribution<double> exponent(-45.0, 8.0);
  long checked = 0, wrong = 0;
  for (double dt : {1e-3, 1e-4, 2.5e-3, 0.05, 7e-4}) {
    for (int i = 0; i < 200000; ++i, ++checked) {
      const double h = dt * std::exp2(exponent(random));
      wrong += step_rung(h, dt) != rung_formula(h, dt);
    }
    for (int j = kLowRung - 20; j <= kHighRung + 20; ++j) {  // the rungs and their neighbours
      const double on = dt * std::pow(2.0, j / 16.0);
      for (double h : {on, std::nextafter(on, 0.0), std::nextafter(on, 1e9), on * (1 + 1e-12),
                       on * (1 - 1e-12), on * (1 + 3e-16)}) {
        wrong += step_rung(h, dt) != rung_formula(h, dt);
        ++checked;
      }
    }
  }
  for (double err = 0.0; err < 3e-3; err += 1e-7, ++checked)
    wrong += step_growth(std::max(err, 1e-10)) != growth_formula(err);
  for (double err : {0.0, 1e-300, 1e-10, 9.999999e-4, 1e-3, 1.0497e-3, 1.0499e-3, 1.0, 1e6}) {
    wrong += step_growth(std::max(err, 1e-10)) != growth_formula(err);
    ++checked;
  }
  std::printf("%ld %ld\n", checked, wrong);
}
"""


def test_step_rung_and_growth_equal_their_formulas(tmp_path: Path):
    binary = compile_probe(PROGRAM, tmp_path, "ladder")
    run = subprocess.run([str(binary)], capture_output=True, text=True, check=True)
    checked, wrong = (int(word) for word in run.stdout.split())
    assert checked > 1_000_000 and wrong == 0
