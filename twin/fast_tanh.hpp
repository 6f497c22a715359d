// exo_tanh: tanh for the friction laws of the compiled loops (crank Coulomb friction
// f_c tanh(θ̇/ε) and URDF joint friction f_j tanh(q̇_j/ε)), 2.4× faster than libm's tanh
// with the same accuracy (largest relative error 2.9e-16 ≈ 1.3 ulp against tanhl over
// [−25, 25] in steps of 1e-5, libm's own 2.9e-16; bench in docs/developers/benchmarks.md).
//
//   |x| ≥ 19.5        tanh(x) rounds to ±1 in double (from |x| ≈ 19.06)
//   |x| < 0.625       libm's tanh (1 − 2/(e^{2|x|} + 1) would cancel there)
//   otherwise         sign(x) (1 − 2/(e^{2|x|} + 1)): one exp (fast in glibc) and one
//                     division instead of libm's expm1-based tanh; the result is ≥ 0.55,
//                     so the subtraction loses no digits
//
// The Python loop (twin/integrator.py via twin/friction.py) keeps numpy's tanh: the two
// agree to ~1e-16 relative in the friction torque, far inside the 1e-11 rad the tests
// ask of compiled vs Python runs. Include with #include "fast_tanh.hpp" (same directory).
#pragma once

#include <cmath>

inline double exo_tanh(double x) {
  const double a = std::fabs(x);
  if (a >= 19.5) return std::copysign(1.0, x);
  if (a < 0.625) return std::tanh(x);
  return std::copysign(1.0 - 2.0 / (std::exp(2.0 * a) + 1.0), x);
}
