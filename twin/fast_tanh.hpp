// exo_tanh: tanh for the friction laws of the compiled loops (crank Coulomb friction
// f_c tanh(θ̇/ε) and URDF joint friction f_j tanh(q̇_j/ε)), about twice as fast as libm's tanh
// and at least as accurate (tests/test_fast_tanh.py: within 1 ulp of the 80-bit tanhl on the
// rational branch, measured 0.86 ulp over 5e6 points against libm's 2.2 ulp; the exp branch
// 2.9e-16 relative, libm's own 2.9e-16; bench in docs/developers/benchmarks.md).
//
//   |x| ≥ 19.5        tanh(x) rounds to ±1 in double (from |x| ≈ 19.06)
//   |x| < 0.625       x + x³ P(x²)/Q(x²), the rational approximation of Cephes' tanh.c
//                     (S. L. Moshier; degrees 2/3, relative error 2.5e-16 by its author);
//                     evaluated on |x| with the sign put back, so tanh(−0) = −0. A crank
//                     at rest or holding (θ̇ ≈ 0) is on this branch: libm's expm1-based
//                     tanh here was 11 % of the elastic-object batch's CPU
//   otherwise         sign(x) (1 − 2/(e^{2|x|} + 1)): one exp (fast in glibc) and one
//                     division instead of libm's expm1-based tanh; the result is ≥ 0.55,
//                     so the subtraction loses no digits
//
// The Python loop (twin/integrator.py via twin/friction.py) keeps numpy's tanh: the two
// agree to ~1e-16 relative in the friction torque, far inside the 1e-11 rad the tests
// ask of compiled vs Python runs. Include with #include "fast_tanh.hpp" (same directory).
#pragma once

#include <cmath>

// tanh(a) for 0 ≤ a < 0.625 (Cephes' tanh.c rational approximation, Horner form).
inline double exo_tanh_small(double a) {
  const double s = a * a;
  const double p =
      (-9.64399179425052238628e-1 * s - 9.92877231001918586564e1) * s - 1.61468768441708447952e3;
  const double q = ((s + 1.12811678491632931402e2) * s + 2.23548839060100448583e3) * s +
                   4.84406305325125486048e3;
  return a + a * s * (p / q);
}

inline double exo_tanh(double x) {
  const double a = std::fabs(x);
  if (a >= 19.5) return std::copysign(1.0, x);
  if (a < 0.625) return std::copysign(exo_tanh_small(a), x);
  return std::copysign(1.0 - 2.0 / (std::exp(2.0 * a) + 1.0), x);
}
