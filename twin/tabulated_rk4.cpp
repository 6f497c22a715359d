// Fixed-step RK4 on the tabulated reduced model, compiled (loaded by twin/native.py).
//
// The same algorithm as twin/integrator.py — classic RK4 on (θ, θ̇), steps split exactly at
// torque-profile breakpoints, contact events located by Illinois regula falsi and each side
// integrated in its own contact regime — with the right-hand side of
// TabulatedDynamics._make_acceleration (piecewise cubics in θ). Only the table, the friction
// and contact constants and the piecewise-linear torque profile cross the boundary; the
// integration runs in chunks so Python can report progress between them.
// tests/test_native.py checks it against the Python integrator.
//
// Units: SI throughout (rad, rad/s, s, N·m, m).

#include <algorithm>
#include <cmath>
#include <vector>

namespace {

enum Status : int {
  kDone = 0,
  kOutOfTable = 1,  // a stage left the tabulated range (θ in the fail value)
  kNonFinite = 2,   // a non-finite state appeared (time in the fail value)
};

struct OutOfTable {
  double theta;
};

struct Tabulated {
  const double* coefficients;  // (cells, channels, 4) power coefficients in s = θ − θ_k
  long cells;
  int channels;
  double low, high, step, inverse_step;
  bool with_contact;
  double viscous, coulomb, epsilon;  // crank friction [N·m·s/rad], [N·m], [rad/s]
  double stiffness, damping;         // contact k [N/m], c [N·s/m]
  std::vector<double> knot_times, knot_torques;  // piecewise-linear τ_m(t)
  std::vector<double> breakpoints;               // sorted [s]
  std::vector<long> split_steps;                 // sorted step indices holding a breakpoint
};

inline double cubic(const double* c, double s) { return c[0] + s * (c[1] + s * (c[2] + s * c[3])); }

// regime: −1 decide from the state, 0 contact forced off, 1 forced on.
double acceleration(const Tabulated& T, double theta, double theta_dot, double motor_torque,
                    int regime) {
  const double x = (theta - T.low) * T.inverse_step;
  if (!(std::fabs(x) < 1e15)) throw OutOfTable{theta};
  long index = static_cast<long>(x);  // truncation toward zero, as Python's int()
  const long last = T.cells - 1;
  if (index < 0 || index > last) {
    if (!(T.low - 1e-12 <= theta && theta <= T.high + 1e-12)) throw OutOfTable{theta};
    index = index < 0 ? 0 : last;
  }
  const double s = theta - (T.low + index * T.step);
  const double* c = T.coefficients + 4 * T.channels * index;
  double load = T.viscous * theta_dot +
                (T.coulomb != 0.0 ? T.coulomb * std::tanh(theta_dot / T.epsilon) : 0.0) +
                cubic(c + 4, s) * theta_dot * theta_dot + cubic(c + 8, s) + cubic(c + 12, s) +
                cubic(c + 16, s) * theta_dot;
  if (T.with_contact && regime != 0) {
    const double depth = cubic(c + 20, s);
    if (depth > 0.0 || regime == 1) {
      const double slope = cubic(c + 24, s);
      const double force = T.stiffness * depth + T.damping * slope * theta_dot;
      if (force > 0.0 || regime == 1) load += force * slope;
    }
  }
  return (motor_torque - load) / cubic(c, s);
}

// Contact gap g = min(δ, δ + (c/k) δ̇) [m] (ContactModel.gap); −1 without contact.
double gap(const Tabulated& T, double theta, double theta_dot) {
  if (!T.with_contact) return -1.0;
  long index = static_cast<long>((theta - T.low) / T.step);
  index = std::min(std::max(index, 0L), T.cells - 1);
  const double s = theta - (T.low + index * T.step);
  const double* c = T.coefficients + 4 * T.channels * index;
  const double depth = cubic(c + 20, s);
  const double rate = cubic(c + 24, s) * theta_dot;
  if (T.stiffness <= 0.0) return depth;
  return std::min(depth, depth + T.damping / T.stiffness * rate);
}

// τ_m(t) [N·m] from the knots (np.interp with zero outside; ties take the right value).
double profile(const Tabulated& T, double t) {
  const std::vector<double>& x = T.knot_times;
  if (x.empty() || t < x.front() || t > x.back()) return 0.0;
  const long j = static_cast<long>(std::upper_bound(x.begin(), x.end(), t) - x.begin()) - 1;
  if (j >= static_cast<long>(x.size()) - 1) return T.knot_torques.back();
  const double slope = (T.knot_torques[j + 1] - T.knot_torques[j]) / (x[j + 1] - x[j]);
  return slope * (t - x[j]) + T.knot_torques[j];
}

struct State {
  double theta, theta_dot;
};

State rk4_step(const Tabulated& T, double t, double theta, double theta_dot, double h, double a1,
               int regime) {
  const double half = 0.5 * h;
  const double tau_mid = profile(T, t + half);
  const double v2 = theta_dot + half * a1;
  const double a2 = acceleration(T, theta + half * theta_dot, v2, tau_mid, regime);
  const double v3 = theta_dot + half * a2;
  const double a3 = acceleration(T, theta + half * v2, v3, tau_mid, regime);
  const double v4 = theta_dot + h * a3;
  const double a4 = acceleration(T, theta + h * v3, v4, profile(T, t + h), regime);
  return {theta + h * (theta_dot + 2.0 * v2 + 2.0 * v3 + v4) / 6.0,
          theta_dot + h * (a1 + 2.0 * a2 + 2.0 * a3 + a4) / 6.0};
}

State piecewise(const Tabulated& T, double t, double theta, double theta_dot,
                const std::vector<double>& ends, double a1) {
  double start = 0.0;
  for (const double end : ends) {
    const double h = end - start;
    if (h > 1e-15) {
      if (start > 0.0) a1 = acceleration(T, theta, theta_dot, profile(T, t + start), -1);
      const State next = rk4_step(T, t + start, theta, theta_dot, h, a1, -1);
      theta = next.theta;
      theta_dot = next.theta_dot;
    }
    start = end;
  }
  return {theta, theta_dot};
}

State through_event(const Tabulated& T, double t, double theta, double theta_dot, double dt,
                    double g_start, double g_end) {
  const bool before = g_start > 0.0, after = g_end > 0.0;
  const int regime_before = before ? 1 : 0, regime_after = after ? 1 : 0;
  const double a_start = acceleration(T, theta, theta_dot, profile(T, t), regime_before);
  double low = 0.0, high = dt, g_low = g_start, g_high = g_end;
  int side = 0;
  double h = 0.5 * dt;
  for (int iteration = 0; iteration < 60; ++iteration) {
    h = (low * g_high - high * g_low) / (g_high - g_low);
    if (!(low < h && h < high)) h = 0.5 * (low + high);
    const State probe = rk4_step(T, t, theta, theta_dot, h, a_start, regime_before);
    const double g = gap(T, probe.theta, probe.theta_dot);
    if (std::fabs(g) < 1e-15 || high - low <= 1e-12 * dt) break;
    if ((g > 0.0) == before) {
      low = h;
      g_low = g;
      if (side == -1) g_high *= 0.5;
      side = -1;
    } else {
      high = h;
      g_high = g;
      if (side == 1) g_low *= 0.5;
      side = 1;
    }
  }
  const State event = rk4_step(T, t, theta, theta_dot, h, a_start, regime_before);
  const double a_event =
      acceleration(T, event.theta, event.theta_dot, profile(T, t + h), regime_after);
  return rk4_step(T, t + h, event.theta, event.theta_dot, dt - h, a_event, regime_after);
}

}  // namespace

extern "C" {

void* exo_tab_create(const double* coefficients, long cells, int channels, double low,
                     double high, double step, double viscous, double coulomb, double epsilon,
                     double stiffness, double damping, const double* knot_times,
                     const double* knot_torques, long n_knots, const double* breakpoints,
                     long n_breakpoints, const long* split_steps, long n_split) {
  Tabulated* T = new Tabulated;
  T->coefficients = coefficients;
  T->cells = cells;
  T->channels = channels;
  T->low = low;
  T->high = high;
  T->step = step;
  T->inverse_step = 1.0 / step;
  T->with_contact = channels > 5;
  T->viscous = viscous;
  T->coulomb = coulomb;
  T->epsilon = epsilon;
  T->stiffness = stiffness;
  T->damping = damping;
  T->knot_times.assign(knot_times, knot_times + n_knots);
  T->knot_torques.assign(knot_torques, knot_torques + n_knots);
  T->breakpoints.assign(breakpoints, breakpoints + n_breakpoints);
  std::sort(T->breakpoints.begin(), T->breakpoints.end());
  T->split_steps.assign(split_steps, split_steps + n_split);
  std::sort(T->split_steps.begin(), T->split_steps.end());
  return T;
}

void exo_tab_destroy(void* handle) { delete static_cast<Tabulated*>(handle); }

// Integrate grid steps [n_begin, n_end) of width dt. `state` holds θ, θ̇, the first-stage
// acceleration a1 and the contact gap at the current grid point (in and out); at n_begin = 0
// pass a1 = NaN to have it (and the gap) computed. Grid states n_begin + 1 … are written to
// out_theta / out_theta_dot at their step index (state 0 as well when n_begin = 0).
// Returns a Status; *completed is the last grid index reached; *events counts contact
// events; *fail_value is θ (out of table) or t (non-finite).
int exo_tab_run(void* handle, double dt, long n_begin, long n_end, const double* torque_full,
                const double* torque_half, double* state, double* out_theta,
                double* out_theta_dot, long* completed, long* events, double* fail_value) {
  const Tabulated& T = *static_cast<Tabulated*>(handle);
  double theta = state[0], theta_dot = state[1], a1 = state[2], g_start = state[3];
  const double half = 0.5 * dt;
  long n = n_begin;
  *completed = n_begin - 1;
  try {
    if (std::isnan(a1)) {
      a1 = acceleration(T, theta, theta_dot, torque_full[n_begin], -1);
      out_theta[n_begin] = theta;
      out_theta_dot[n_begin] = theta_dot;
      g_start = T.with_contact ? gap(T, theta, theta_dot) : 0.0;
    }
    *completed = n_begin;
    auto split = std::lower_bound(T.split_steps.begin(), T.split_steps.end(), n_begin);
    for (; n < n_end; ++n) {
      const double t = n * dt;
      State next;
      while (split != T.split_steps.end() && *split < n) ++split;
      if (split != T.split_steps.end() && *split == n) {
        std::vector<double> ends;
        for (const double b : T.breakpoints)
          if (t < b && b < t + dt) ends.push_back(b - t);
        std::sort(ends.begin(), ends.end());
        ends.push_back(dt);
        next = piecewise(T, t, theta, theta_dot, ends, a1);
      } else {
        const double tau_mid = torque_half[n];
        const double v2 = theta_dot + half * a1;
        const double a2 = acceleration(T, theta + half * theta_dot, v2, tau_mid, -1);
        const double v3 = theta_dot + half * a2;
        const double a3 = acceleration(T, theta + half * v2, v3, tau_mid, -1);
        const double v4 = theta_dot + dt * a3;
        const double a4 = acceleration(T, theta + dt * v3, v4, torque_full[n + 1], -1);
        next = {theta + dt * (theta_dot + 2.0 * v2 + 2.0 * v3 + v4) / 6.0,
                theta_dot + dt * (a1 + 2.0 * a2 + 2.0 * a3 + a4) / 6.0};
      }
      if (T.with_contact) {
        double g_end = gap(T, next.theta, next.theta_dot);
        if ((g_start > 0.0) != (g_end > 0.0)) {
          next = through_event(T, t, theta, theta_dot, dt, g_start, g_end);
          g_end = gap(T, next.theta, next.theta_dot);
          *events += 1;
        }
        g_start = g_end;
      }
      if (!(std::isfinite(next.theta) && std::isfinite(next.theta_dot))) {
        *fail_value = (n + 1) * dt;
        return kNonFinite;
      }
      theta = next.theta;
      theta_dot = next.theta_dot;
      a1 = acceleration(T, theta, theta_dot, torque_full[n + 1], -1);
      out_theta[n + 1] = theta;
      out_theta_dot[n + 1] = theta_dot;
      *completed = n + 1;
      state[0] = theta;
      state[1] = theta_dot;
      state[2] = a1;
      state[3] = g_start;
    }
  } catch (const OutOfTable& error) {
    *fail_value = error.theta;
    return kOutOfTable;
  }
  state[0] = theta;
  state[1] = theta_dot;
  state[2] = a1;
  state[3] = g_start;
  return kDone;
}

}  // extern "C"
