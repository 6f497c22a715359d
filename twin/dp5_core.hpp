// The Dormand–Prince 5(4) tableau and its continuous extension, shared by the compiled
// loops (tabulated_rk4.cpp, direct_dp5.cpp) and written as twin/integrator.py writes them
// (the same operations in the same order, so the loops agree with it to round-off).
//
// Dense output: Hairer's DOPRI5 continuous extension, 4th order, from the seven FSAL
// stages of an accepted sub-step (k2 has no weight). For a component y with values y0, y1
// at the sub-step's ends, stage derivatives k1, k3 … k7 and sub-step h [s], at
// σ = (t − t0)/h ∈ [0, 1]:
//   y(σ) = y0 + σ (Δ + (1 − σ) (h k1 − Δ + σ (Δ − h k7 − (h k1 − Δ) + (1 − σ) h Σ d_i k_i)))
// with Δ = y1 − y0.
#pragma once

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>

namespace exo_dp5 {

constexpr double kC2 = 1.0 / 5, kC3 = 3.0 / 10, kC4 = 4.0 / 5, kC5 = 8.0 / 9;
constexpr double kA21 = 1.0 / 5;
constexpr double kA31 = 3.0 / 40, kA32 = 9.0 / 40;
constexpr double kA41 = 44.0 / 45, kA42 = -56.0 / 15, kA43 = 32.0 / 9;
constexpr double kA51 = 19372.0 / 6561, kA52 = -25360.0 / 2187, kA53 = 64448.0 / 6561,
                 kA54 = -212.0 / 729;
constexpr double kA61 = 9017.0 / 3168, kA62 = -355.0 / 33, kA63 = 46732.0 / 5247,
                 kA64 = 49.0 / 176, kA65 = -5103.0 / 18656;
constexpr double kB1 = 35.0 / 384, kB3 = 500.0 / 1113, kB4 = 125.0 / 192, kB5 = -2187.0 / 6784,
                 kB6 = 11.0 / 84;
constexpr double kE1 = 71.0 / 57600, kE3 = -71.0 / 16695, kE4 = 71.0 / 1920,
                 kE5 = -17253.0 / 339200, kE6 = 22.0 / 525, kE7 = -1.0 / 40;
constexpr double kD1 = -12715105075.0 / 11282082432.0, kD3 = 87487479700.0 / 32700410799.0,
                 kD4 = -10690763975.0 / 1880347072.0, kD5 = 701980252875.0 / 199316789632.0,
                 kD6 = -1453857185.0 / 822651844.0, kD7 = 69997945.0 / 29380423.0;
constexpr double kHMin = 1e-10;      // shortest sub-step relative to dt
constexpr double kHMax = 16.0;       // longest sub-step relative to dt (integrator.H_MAX)
constexpr double kStopReach = 1e-9;  // "on" a range boundary [rad]
constexpr double kStopZone = 1e-5;   // a stage failure this close to a boundary is the stop

// The ladder's rungs 2^(j/16) for j in [kLowRung, kHighRung], each std::pow(2.0, j / 16.0)
// (the value the formula of step_rung takes), computed once.
constexpr int kLowRung = -16 * 40, kHighRung = 16 * 6;
struct Ladder {
  double rung[kHighRung - kLowRung + 1];
  Ladder() {
    for (int j = kLowRung; j <= kHighRung; ++j) rung[j - kLowRung] = std::pow(2.0, j / 16.0);
  }
};
inline const Ladder& ladder() {
  static const Ladder table;
  return table;
}

// The sub-step taken for the controller's proposal h [s]: the largest of the geometric
// ladder dt·2^(j/16) not above it (integrator._rung). Round-off differences between the
// loops (Python, compiled, batch) then leave the step sequence unchanged.
//
// The result is dt · 2^(floor(16 log2(h/dt))/16) with libm's log2 and pow, as the formula
// of the last line; the rung is looked up instead: j is found by comparing r = h/dt with
// the tabulated rungs (a first guess from r's binary exponent and mantissa bits), and the
// formula decides only when r is within 1e-12 relative of a rung (there log2's rounding
// could move the floor; elsewhere 16 log2 r is ≥ 1e-11 from an integer, far beyond log2's
// error of a few 1e-15). tests/test_dp5_core.py checks it against the formula.
inline double step_rung(double h, double dt) {
  const double r = h / dt;
  std::uint64_t bits;
  std::memcpy(&bits, &r, sizeof bits);
  const int exponent = static_cast<int>((bits >> 52) & 0x7ff) - 1023;  // r = m · 2^exponent
  if (exponent > -40 && exponent < 6 && !(bits >> 63)) {               // normal, positive
    const std::uint64_t one = 0x3ff0000000000000ULL;
    double mantissa;  // m ∈ [1, 2)
    const std::uint64_t fraction = (bits & 0x000fffffffffffffULL) | one;
    std::memcpy(&mantissa, &fraction, sizeof mantissa);
    int j = 16 * exponent + static_cast<int>(16.0 * (mantissa - 1.0));  // at most 2 low
    if (j < kLowRung) j = kLowRung;
    const double* rung = ladder().rung - kLowRung;
    while (j < kHighRung && rung[j + 1] <= r) ++j;
    while (j > kLowRung && rung[j] > r) --j;
    if (j < kHighRung && rung[j] <= r && r < rung[j + 1] && r - rung[j] > 1e-12 * r &&
        rung[j + 1] - r > 1e-12 * r)
      return dt * rung[j];
  }
  return dt * std::pow(2.0, std::floor(16.0 * std::log2(h / dt)) / 16.0);
}

// min(5, 0.9 err^(−1/4)): the controller's growth of an accepted sub-step (integrator's
// grown), err its error relative to the tolerance (floored at 1e-10 as there). The cap
// binds for err ≤ (0.9/5)^4 = 1.0498e-3; below 1e-3 (0.9 err^(−1/4) ≥ 5.06) the pow is not
// needed for the same result.
inline double step_growth(double err) {
  if (err < 1e-3) return 5.0;
  return std::min(5.0, 0.9 * std::pow(err, -0.25));
}

// The stage derivatives of one component (k1, k3, k4, k5, k6, k7).
struct Stages {
  double k1, k3, k4, k5, k6, k7;
};

// The continuous extension of a component over one sub-step (integrator._dense): its terms
// that do not depend on σ, computed once for all the grid rows inside the sub-step.
struct Dense {
  double y0 = 0.0, difference = 0.0, spline = 0.0, fourth = 0.0, fifth = 0.0;
  Dense() = default;
  Dense(double y0_, double y1, const Stages& k, double h)
      : y0(y0_),
        difference(y1 - y0_),
        spline(h * k.k1 - difference),
        fourth(difference - h * k.k7 - spline),
        fifth(h * (kD1 * k.k1 + kD3 * k.k3 + kD4 * k.k4 + kD5 * k.k5 + kD6 * k.k6 + kD7 * k.k7)) {}
  // y at σ = (t − t0)/h (integrator._dense, the same operations)
  double at(double sigma) const {
    const double rest = 1.0 - sigma;
    return y0 + sigma * (difference + rest * (spline + sigma * (fourth + rest * fifth)));
  }
};

}  // namespace exo_dp5
