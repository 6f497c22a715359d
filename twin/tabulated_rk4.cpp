// Error-controlled integration of the tabulated reduced model, compiled (loaded by
// twin/native.py, driven by twin/tabulated_compiled.py).
//
// The same algorithm as twin/integrator.py, statement for statement: Dormand–Prince 5(4)
// with FSAL on (θ, θ̇, W), adaptive sub-steps not tied to the output grid (local error below
// tolerance · h, at most kHMax output steps, from the ladder of dp5_core.hpp) with the grid
// rows from the continuous extension (dense output, dp5_core.hpp) and events checked at every
// row, sub-steps ending exactly at torque-profile breakpoints, penalty-contact
// events located by Illinois regula falsi (each side integrated in its own regime), the
// rigid stop of an isometric hold (plastic impact, lock, release located on τ_m(t)), end
// stops as events at the table's range, and a work limit. The right-hand side is
// TabulatedDynamics._make_stage (piecewise cubics in θ), written in the same order of
// operations. The run state lives in the handle, so Python can drive it in chunks and
// report progress between them. tests/test_native.py checks it against the Python loop.
//
// Periodic tables (a fully rotating crank) wrap θ into the tabulated turn as
// TabulatedDynamics does and have no end stops; URDF joint Coulomb friction adds
// f_j B_j tanh(B_j θ̇ / ε) per tabulated B_j channel. exo_tab_batch runs the same loop for
// many parameter samples of one table (twin/analysis/batch.py), on several threads (each
// with its own copy of the table): per sample the passive channels P(θ), D(θ), crank
// friction, contact k and c, a motor-torque scale and the initial state change, and the
// peaks (|θ̇|, fingertip force) and θ extremes are tracked over every grid point and
// sub-step end.
//
// Units: SI throughout (rad, rad/s, s, N·m, m, J).

#include <algorithm>
#include <atomic>
#include <cmath>
#include <functional>
#include <system_error>
#include <thread>
#include <vector>

#include "dp5_core.hpp"
#include "fast_tanh.hpp"

namespace {

enum Status : int {
  kDone = 0,
  kEndStop = 1,        // the crank reached the table's range (stop time/θ in info)
  kNonFinite = 2,      // a non-finite state appeared (time in info)
  kToleranceNotMet = 3 // the work limit was hit (time, θ and reason code in info)
};

enum Reason : int { kSubsteps = 1, kEvaluations = 2, kShortStep = 3, kModelFailed = 4 };

struct OutOfTable {
  double theta;
};

using namespace exo_dp5;  // the tableau, its continuous extension, the step limits

struct Run {
  bool started = false;
  long n = 0;  // grid index reached
  double t = 0.0, theta = 0.0, v = 0.0, work = 0.0, a = 0.0, p = 0.0, h = 0.0;
  int regime = -1;  // −1 no contact, 0 off, 1 on (penalty); rigid runs always pass 0
  double g_prev = 0.0;
  bool locked = false;
  double impact_total = 0.0;
  std::size_t bp_index = 0;
  long events = 0, substeps = 0, rejected = 0, evaluations = 0, samples = 0;
  long attempts = 0;  // sub-steps tried since the last grid row (max_substeps)
  double max_error = 0.0;
  // tracked for exo_tab_batch (Tabulated::track): over grid points and sub-step ends
  double peak_speed = 0.0, peak_force = 0.0, theta_min = 0.0, theta_max = 0.0;
};

// (alignas: the copies of a threaded batch sit side by side and count into their run
// state all the time; a cache line of their own each)
struct alignas(64) Tabulated {
  const double* coefficients;  // (cells, channels, 4) power coefficients in s = θ − θ_k
  long cells;
  int channels;
  double low, high, step, inverse_step;
  bool with_contact;
  double viscous, coulomb, epsilon;  // crank friction [N·m·s/rad], [N·m], [rad/s]
  double stiffness, damping;         // contact k [N/m], c [N·s/m]
  std::vector<double> knot_times, knot_torques;  // piecewise-linear τ_m(t)
  std::vector<double> knot_slopes;               // per segment (np.interp's slope)
  std::vector<double> breakpoints;               // sorted [s]
  bool rigid = false;
  double tolerance = 1e-8;
  long max_substeps = 20000, max_evaluations = 20000000;
  double* samples = nullptr;  // (capacity, 3): t, θ, θ̇ at sub-step ends off the grid
  long capacity = 0;
  double period = 0.0;  // > 0: periodic table, θ wrapped into [low, high) (no end stops)
  std::vector<long> friction_offsets;   // 4 · channel of each joint-friction B_j channel
  std::vector<double> friction_coulomb;  // its f_j [N·m]
  double torque_scale = 1.0;             // multiplier on τ_m(t) (batch samples)
  long knot_hint = 0;                    // last knot segment used by profile()
  bool track = false;                    // track peaks and θ extremes (exo_tab_batch)
  bool grid_work = true;                 // write W at the grid rows (exo_tab_batch: not)
  // per cell: its δ(θ) cubic is negative on the whole cell by a safe bound (mark_apart),
  // so there the gap is < 0 and the fingertip force 0 (empty: not known, e.g. periodic)
  std::vector<unsigned char> apart;
  Run run;
};

// Python's float modulo (the sign of the divisor).
inline double python_mod(double x, double y) {
  double mod = std::fmod(x, y);
  if (mod != 0.0) {
    if ((y < 0.0) != (mod < 0.0)) mod += y;
  } else {
    mod = std::copysign(0.0, y);
  }
  return mod;
}

// θ wrapped into the tabulated turn outside it (TabulatedDynamics._wrap / the stage).
inline double wrap(const Tabulated& T, double theta) {
  if (T.period > 0.0 && !(T.low <= theta && theta < T.high))
    return T.low + python_mod(theta - T.low, T.period);
  return theta;
}

struct Eval {
  double a, p;
};

// TabulatedDynamics._make_stage. regime: −1 decide from the state, 0 off, 1 on.
Eval stage(Tabulated& T, double theta, double v, double tau, int regime) {
  T.run.evaluations += 1;
  theta = wrap(T, theta);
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
  double load = T.viscous * v + (T.coulomb != 0.0 ? T.coulomb * exo_tanh(v / T.epsilon) : 0.0) +
                c[12] + s * (c[13] + s * (c[14] + s * c[15])) +
                (c[16] + s * (c[17] + s * (c[18] + s * c[19]))) * v;
  if (T.with_contact && regime != 0) {
    const double depth = c[20] + s * (c[21] + s * (c[22] + s * c[23]));
    if (depth > 0.0 || regime == 1) {
      const double slope = c[24] + s * (c[25] + s * (c[26] + s * c[27]));
      const double force = T.stiffness * depth + T.damping * slope * v;
      if (force > 0.0 || regime == 1) load += force * slope;
    }
  }
  for (std::size_t j = 0; j < T.friction_offsets.size(); ++j) {
    const double* f = c + T.friction_offsets[j];
    const double b = f[0] + s * (f[1] + s * (f[2] + s * f[3]));
    load += b * T.friction_coulomb[j] * exo_tanh(b * v * (1.0 / T.epsilon));
  }
  const double net = tau - load;
  const double conservative =
      (c[4] + s * (c[5] + s * (c[6] + s * c[7]))) * v * v + (c[8] + s * (c[9] + s * (c[10] + s * c[11])));
  return {(net - conservative) / (c[0] + s * (c[1] + s * (c[2] + s * c[3]))), net * v};
}

// The cell of θ [rad] (θ wrapped into a periodic table's turn; clipped to the table).
inline long cell_index(const Tabulated& T, double theta) {
  const long index = static_cast<long>((theta - T.low) / T.step);
  return std::min(std::max(index, 0L), T.cells - 1);
}

const double* cell(const Tabulated& T, double theta, double* s) {
  theta = wrap(T, theta);
  const long index = cell_index(T, theta);
  *s = theta - (T.low + index * T.step);
  return T.coefficients + 4 * T.channels * index;
}

// Whether θ [rad] is in a cell where δ < 0 throughout (T.apart; a non-periodic table): the
// gap min(δ, δ + (c/k) δ̇) ≤ δ is negative and the contact pushes nothing, whatever θ̇ is.
inline bool surely_apart(const Tabulated& T, double theta) {
  return !T.apart.empty() && T.apart[cell_index(T, theta)] != 0;
}

// T.apart from the δ(θ) channel (power coefficients 20–23): a cell is apart when
// δ_k + |δ'_k| h + |δ''_k| h² + |δ'''_k| h³ (≥ δ anywhere in the cell, h the cell width with
// a margin for θ's rounding) is below zero by more than 1e-9 of its terms' magnitude, far
// beyond the rounding of the cubic's evaluation. Periodic tables are not marked.
void mark_apart(Tabulated& T) {
  T.apart.clear();
  if (!T.with_contact || T.period > 0.0) return;
  const double h = T.step * (1.0 + 1e-6);
  T.apart.resize(static_cast<std::size_t>(T.cells));
  for (long i = 0; i < T.cells; ++i) {
    const double* c = T.coefficients + 4 * T.channels * i + 20;
    const double spread =
        std::fabs(c[1]) * h + std::fabs(c[2]) * h * h + std::fabs(c[3]) * h * h * h;
    const double bound = c[0] + spread;
    T.apart[i] = bound + 1e-9 * (std::fabs(c[0]) + spread) < 0.0 ? 1 : 0;
  }
}

// Contact gap g = min(δ, δ + (c/k) δ̇) [m] (ContactModel.gap); −1 without contact.
double gap(const Tabulated& T, double theta, double v) {
  if (!T.with_contact) return -1.0;
  if (T.period > 0.0) theta = T.low + python_mod(theta - T.low, T.period);
  double s;
  const double* c = cell(T, theta, &s);
  const double depth = c[20] + s * (c[21] + s * (c[22] + s * c[23]));
  const double rate = (c[24] + s * (c[25] + s * (c[26] + s * c[27]))) * v;
  if (T.stiffness <= 0.0) return depth;
  return std::min(depth, depth + T.damping / T.stiffness * rate);
}

double slope_at(const Tabulated& T, double theta) {
  double s;
  const double* c = cell(T, theta, &s);
  return c[24] + s * (c[25] + s * (c[26] + s * c[27]));
}

double inertia_at(const Tabulated& T, double theta) {
  double s;
  const double* c = cell(T, theta, &s);
  return c[0] + s * (c[1] + s * (c[2] + s * c[3]));
}

// τ_m(t) [N·m] from the knots (np.interp with zero outside; ties take the right value).
double profile(Tabulated& T, double t) {
  const std::vector<double>& x = T.knot_times;
  const long last = static_cast<long>(x.size()) - 1;
  if (x.empty() || t < x.front() || t > x.back()) return 0.0;
  // j = the last knot ≤ t (upper_bound − 1), found from the previous call's segment
  long j = T.knot_hint;
  if (!(j >= 0 && j <= last && x[j] <= t && (j == last || t < x[j + 1])))
    j = static_cast<long>(std::upper_bound(x.begin(), x.end(), t) - x.begin()) - 1;
  T.knot_hint = j;
  double value;
  if (j >= last) {
    value = T.knot_torques.back();
  } else {
    value = T.knot_slopes[j] * (t - x[j]) + T.knot_torques[j];
  }
  return T.torque_scale == 1.0 ? value : T.torque_scale * value;
}

struct Step {
  double theta, v, work, a, p, e_theta, e_v;
  Stages k_theta, k_v, k_work;  // for the continuous extension (dp5_core.hpp)
};

Step dp5(Tabulated& T, double t, double theta, double v, double work, double h, double a1,
         double p1, int regime) {
  const double v2 = v + h * kA21 * a1;
  const Eval k2 = stage(T, theta + h * kA21 * v, v2, profile(T, t + kC2 * h), regime);
  const double v3 = v + h * (kA31 * a1 + kA32 * k2.a);
  const Eval k3 = stage(T, theta + h * (kA31 * v + kA32 * v2), v3, profile(T, t + kC3 * h), regime);
  const double v4 = v + h * (kA41 * a1 + kA42 * k2.a + kA43 * k3.a);
  const Eval k4 = stage(T, theta + h * (kA41 * v + kA42 * v2 + kA43 * v3), v4,
                        profile(T, t + kC4 * h), regime);
  const double v5 = v + h * (kA51 * a1 + kA52 * k2.a + kA53 * k3.a + kA54 * k4.a);
  const Eval k5 = stage(T, theta + h * (kA51 * v + kA52 * v2 + kA53 * v3 + kA54 * v4), v5,
                        profile(T, t + kC5 * h), regime);
  const double v6 = v + h * (kA61 * a1 + kA62 * k2.a + kA63 * k3.a + kA64 * k4.a + kA65 * k5.a);
  const Eval k6 =
      stage(T, theta + h * (kA61 * v + kA62 * v2 + kA63 * v3 + kA64 * v4 + kA65 * v5), v6,
            profile(T, t + h), regime);
  Step out;
  out.theta = theta + h * (kB1 * v + kB3 * v3 + kB4 * v4 + kB5 * v5 + kB6 * v6);
  out.v = v + h * (kB1 * a1 + kB3 * k3.a + kB4 * k4.a + kB5 * k5.a + kB6 * k6.a);
  out.work = work + h * (kB1 * p1 + kB3 * k3.p + kB4 * k4.p + kB5 * k5.p + kB6 * k6.p);
  const Eval k7 = stage(T, out.theta, out.v, profile(T, t + h), regime);
  out.a = k7.a;
  out.p = k7.p;
  out.e_theta = h * (kE1 * v + kE3 * v3 + kE4 * v4 + kE5 * v5 + kE6 * v6 + kE7 * out.v);
  out.e_v = h * (kE1 * a1 + kE3 * k3.a + kE4 * k4.a + kE5 * k5.a + kE6 * k6.a + kE7 * k7.a);
  out.k_theta = {v, v3, v4, v5, v6, out.v};
  out.k_v = {a1, k3.a, k4.a, k5.a, k6.a, k7.a};
  out.k_work = {p1, k3.p, k4.p, k5.p, k6.p, k7.p};
  return out;
}

// integrator._illinois
double illinois(const std::function<double(double)>& f, double low, double high, double f_low,
                double f_high, double width) {
  int side = 0;
  double x = 0.5 * (low + high);
  for (int iteration = 0; iteration < 80; ++iteration) {
    x = (low * f_high - high * f_low) / (f_high - f_low);
    if (!(low < x && x < high)) x = 0.5 * (low + high);
    const double fx = f(x);
    if (fx == 0.0 || high - low <= width) break;
    if ((fx > 0.0) == (f_low > 0.0)) {
      low = x;
      f_low = fx;
      if (side == -1) f_high *= 0.5;
      side = -1;
    } else {
      high = x;
      f_high = fx;
      if (side == 1) f_low *= 0.5;
      side = 1;
    }
  }
  return x;
}

double push(Tabulated& T, double theta, double t) {
  const double accel = stage(T, theta, 0.0, profile(T, t), 0).a;
  return slope_at(T, theta) >= 0.0 ? accel : -accel;
}

}  // namespace

extern "C" {

void* exo_tab_create(const double* coefficients, long cells, int channels, double low,
                     double high, double step, double viscous, double coulomb, double epsilon,
                     double stiffness, double damping, const double* knot_times,
                     const double* knot_torques, long n_knots, const double* breakpoints,
                     long n_breakpoints, const long* /*split_steps*/, long /*n_split*/) {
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
  for (long j = 0; j + 1 < n_knots; ++j)
    T->knot_slopes.push_back((knot_torques[j + 1] - knot_torques[j]) /
                             (knot_times[j + 1] - knot_times[j]));
  T->breakpoints.assign(breakpoints, breakpoints + n_breakpoints);
  std::sort(T->breakpoints.begin(), T->breakpoints.end());
  return T;
}

void exo_tab_destroy(void* handle) { delete static_cast<Tabulated*>(handle); }

// Settings of the next run (and a reset): rigid stop, tolerance [rad/s], work limits, the
// initial state θ0 [rad], θ̇0 [rad/s], and the buffer for sub-step samples (capacity rows of
// t, θ, θ̇; the count is reported in info[11], rows past the capacity are dropped).
void exo_tab_configure(void* handle, int rigid, double tolerance, long max_substeps,
                       long max_evaluations, double theta0, double theta_dot0, double* samples,
                       long capacity) {
  Tabulated& T = *static_cast<Tabulated*>(handle);
  T.samples = samples;
  T.capacity = capacity;
  T.rigid = rigid != 0;
  T.tolerance = tolerance;
  T.max_substeps = max_substeps;
  T.max_evaluations = max_evaluations;
  T.run = Run();
  T.run.theta = theta0;
  T.run.v = theta_dot0;
}

// Integrate output steps up to grid index n_end (of `steps`, width dt), continuing the
// configured run. Grid states are written at their index to out_theta, out_v, out_work,
// out_impact (cumulative impact loss) and out_locked (1.0 / 0.0). *completed is the last
// grid index reached, *events the contact events. info (in/out, 12 doubles): substeps,
// rejected, evaluations, max local error, stop time, stop θ, fail time, fail θ, fail
// reason, fail stage θ, impacts, samples. Returns a Status.
int exo_tab_run(void* handle, double dt, long steps, long n_end, double* out_theta, double* out_v,
                double* out_work, double* out_impact, double* out_locked, long* completed,
                long* events, double* info) {
  Tabulated& T = *static_cast<Tabulated*>(handle);
  Run& R = T.run;
  // a periodic table has no end stops (θ wraps): the run's range is unbounded
  const double low = T.period > 0.0 ? -INFINITY : T.low;
  const double high = T.period > 0.0 ? INFINITY : T.high;
  const double h_min = kHMin * dt, h_max = kHMax * dt, near = 1e-12 * dt;
  const double t_end = static_cast<double>(steps) * dt;
  int status = kDone;
  // peaks of exo_tab_batch at a state on the path (grid point or sub-step end)
  auto track = [&](double t, double theta, double v) {
    R.peak_speed = std::max(R.peak_speed, std::fabs(v));
    R.theta_min = std::min(R.theta_min, theta);
    R.theta_max = std::max(R.theta_max, theta);
    if (!T.with_contact) return;
    double force = 0.0;
    if (R.locked) {  // statics of the rigid hold: F = I_eff θ̈_free / (dδ/dθ)
      const long evaluations = R.evaluations;
      force = inertia_at(T, theta) * stage(T, theta, 0.0, profile(T, t), 0).a /
              slope_at(T, theta);
      R.evaluations = evaluations;
    } else if (!T.rigid && !surely_apart(T, theta)) {  // ContactModel.force_magnitude
      double s;                                         // on the tabulated δ, dδ/dθ
      const double* c = cell(T, theta, &s);
      const double depth = c[20] + s * (c[21] + s * (c[22] + s * c[23]));
      if (depth > 0.0) {
        const double rate = (c[24] + s * (c[25] + s * (c[26] + s * c[27]))) * v;
        force = std::max(T.stiffness * depth + T.damping * rate, 0.0);
      }
    }
    R.peak_force = std::max(R.peak_force, force);
  };
  // grid row R.n at (θ, θ̇, W)
  auto record = [&](double theta, double v, double work) {
    if (T.track) track(static_cast<double>(R.n) * dt, theta, v);
    out_theta[R.n] = theta;
    out_v[R.n] = v;
    out_work[R.n] = work;
    out_impact[R.n] = R.impact_total;
    out_locked[R.n] = R.locked ? 1.0 : 0.0;
    *completed = R.n;
  };
  auto finish = [&](int code) {
    info[0] = static_cast<double>(R.substeps);
    info[1] = static_cast<double>(R.rejected);
    info[2] = static_cast<double>(R.evaluations);
    info[3] = R.max_error;
    info[11] = static_cast<double>(R.samples);
    *events = R.events;
    return code;
  };
  auto fail = [&](int reason, double bad) {
    info[6] = R.t;
    info[7] = R.theta;
    info[8] = reason;
    info[9] = bad;
    return finish(kToleranceNotMet);
  };
  try {
    if (!R.started) {
      R.started = true;
      R.regime = -1;
      if (T.with_contact) {
        R.g_prev = gap(T, R.theta, R.v);
        if (T.rigid) {
          R.regime = 0;
          if (R.g_prev > 0.0) {
            const double energy = 0.5 * inertia_at(T, R.theta) * R.v * R.v;
            if (energy != 0.0) {
              R.impact_total += energy;
              info[10] += 1.0;
            }
            R.v = 0.0;
            R.locked = push(T, R.theta, 0.0) >= 0.0;
            R.g_prev = gap(T, R.theta, 0.0);  // the real gap: see the lock test
          }
        } else {
          R.regime = R.g_prev > 0.0 ? 1 : 0;
        }
      }
      const Eval first = stage(T, R.theta, R.v, profile(T, 0.0), R.regime);
      R.a = first.a;
      R.p = first.p;
      R.h = dt;
      R.n = 0;
      R.t = 0.0;
      R.theta_min = R.theta_max = R.theta;
      record(R.theta, R.v, R.work);
    }
    const std::vector<double>& bp = T.breakpoints;
    while (true) {
      // the grid rows the state has reached (rows inside a sub-step were written from its
      // continuous extension when it was accepted)
      while (R.n < steps && static_cast<double>(R.n + 1) * dt <= R.t + near) {
        R.n += 1;
        R.attempts = 0;
        record(R.theta, R.v, R.work);
      }
      if (R.n >= n_end || R.n >= steps) break;
      const double t_next = static_cast<double>(R.n + 1) * dt;
      while (R.bp_index < bp.size() && bp[R.bp_index] <= R.t + near) ++R.bp_index;
      // sub-steps end exactly at breakpoints and at the run's end, not at the grid
      const double hard =
          R.bp_index < bp.size() && bp[R.bp_index] < t_end - near ? bp[R.bp_index] : t_end;
      if (R.locked) {
        const double seg_end = std::min(hard, t_next);
        if (push(T, R.theta, seg_end) >= 0.0) {
          R.t = seg_end;
          continue;
        }
        const double p_start = push(T, R.theta, R.t);
        const double theta = R.theta;
        R.t = illinois([&](double s) { return push(T, theta, s); }, R.t, seg_end,
                       p_start != 0.0 ? p_start : 1e-300, push(T, R.theta, seg_end),
                       1e-13 * dt);
        R.locked = false;
        R.v = 0.0;
        R.g_prev = gap(T, R.theta, 0.0);
        R.events += 1;
        const Eval k = stage(T, R.theta, 0.0, profile(T, R.t), R.regime);
        R.a = k.a;
        R.p = k.p;
        continue;
      }
      R.attempts += 1;
      if (R.attempts > T.max_substeps) return fail(kSubsteps, NAN);
      if (R.evaluations > T.max_evaluations) return fail(kEvaluations, NAN);
      const double remaining = hard - R.t;
      const double rung = step_rung(R.h, dt);
      bool clipped = rung >= remaining;
      double h = clipped ? remaining : rung;
      Step next;
      try {
        next = dp5(T, R.t, R.theta, R.v, R.work, h, R.a, R.p, R.regime);
      } catch (const OutOfTable& error) {
        const double bad = error.theta;
        const bool at_end = bad >= high - kStopZone || bad <= low + kStopZone;
        if (at_end && (std::min(high - R.theta, R.theta - low) <= kStopReach || h <= h_min)) {
          info[4] = R.t;
          info[5] = R.theta;
          status = kEndStop;
          break;
        }
        if (h <= h_min) return fail(kModelFailed, bad);
        R.h = 0.25 * h;
        R.rejected += 1;
        continue;
      }
      const double scale = T.tolerance * h;
      const double err =
          std::max(std::fabs(next.e_theta), std::fabs(next.e_v) / std::max(1.0, std::fabs(R.v))) /
          scale;
      if (!std::isfinite(err) || !(std::isfinite(next.theta) && std::isfinite(next.v))) {
        if (h <= h_min) {
          info[6] = R.t;
          return finish(kNonFinite);
        }
        R.h = 0.25 * h;
        R.rejected += 1;
        continue;
      }
      if (err > 1.0) {
        if (h > h_min) {
          R.h = h * std::max(0.1, 0.9 * std::pow(err, -0.25));
          R.rejected += 1;
          continue;
        }
        // a vanishing sub-step over a jump of τ_m(t): passed within one output step's
        // tolerance (the knot profiles declare their kinks, so this is rare here)
        if (std::max(std::fabs(next.e_theta), std::fabs(next.e_v) / std::max(1.0, std::fabs(R.v))) >
            T.tolerance * dt)
          return fail(kShortStep, NAN);
      }
      // accepted. Grid rows inside the sub-step come from its continuous extension, each
      // checked for an event before it is written, then the sub-step's end; an event is
      // located between the last state without one (start or row) and the first with one.
      // event: 0 none, 1 end, 2 contact, 3 lock
      double t_new = clipped ? hard : R.t + h;
      bool sampled = t_new < t_next - near;  // no grid row in the sub-step
      int event = 0;
      double base = 0.0, end_offset = h, f_end = 0.0, bound = high;
      double last_theta = R.theta, last_v = R.v;
      double g_n = 0.0;
      bool extended = false;  // d_theta, d_v, d_work built (at the first row)
      Dense d_theta, d_v, d_work;
      while (R.n < steps && static_cast<double>(R.n + 1) * dt < t_new - near) {
        const double t_row = static_cast<double>(R.n + 1) * dt;
        const double sigma = (t_row - R.t) / h;
        if (!extended) {  // the sub-step's continuous extension, once for its rows
          d_theta = Dense(R.theta, next.theta, next.k_theta, h);
          d_v = Dense(R.v, next.v, next.k_v, h);
          if (T.grid_work) d_work = Dense(R.work, next.work, next.k_work, h);
          extended = true;
        }
        const double th_r = d_theta.at(sigma);
        const double v_r = d_v.at(sigma);
        if (th_r > high || th_r < low) {
          event = 1;
          end_offset = t_row - R.t;
          bound = th_r > high ? high : low;
          f_end = th_r - bound;
        } else if (T.with_contact && !((T.rigid || R.regime == 0) && surely_apart(T, th_r))) {
          // (a row where the crank is surely apart from the object, off it: no event)
          const double g_r = gap(T, th_r, v_r);
          if (T.rigid) {
            // an impact moves the crank deeper than the stop and than where the sub-step
            // started: a crank released on the stop (θ̇ = 0, its gap ±1e-20 m of
            // rounding) is not re-locked where it stands
            if (g_r > 0.0 && g_r > R.g_prev) event = 3;
          } else if ((g_r > 0.0) != (R.regime == 1)) {
            event = 2;
          }
          if (event != 0) {
            end_offset = t_row - R.t;
            f_end = g_r;
          }
        }
        if (event != 0) break;
        R.n += 1;
        R.attempts = 0;
        record(th_r, v_r, T.grid_work ? d_work.at(sigma) : 0.0);
        base = t_row - R.t;
        last_theta = th_r;
        last_v = v_r;
      }
      if (event == 0) {
        if (next.theta > high || next.theta < low) {
          event = 1;
          end_offset = h;
          bound = next.theta > high ? high : low;
          f_end = next.theta - bound;
        } else if (T.with_contact) {
          g_n = gap(T, next.theta, next.v);
          if (T.rigid) {
            if (g_n > 0.0 && g_n > R.g_prev) event = 3;  // (as at the rows above)
          } else if ((g_n > 0.0) != (R.regime == 1)) {
            event = 2;
          }
          end_offset = h;
          f_end = g_n;
        }
      }
      if (event != 0) {
        const double t0 = R.t, th0 = R.theta, v0 = R.v, w0 = R.work, a0 = R.a, p0 = R.p;
        const int regime = R.regime;
        auto probe = [&](double s) { return dp5(T, t0, th0, v0, w0, s, a0, p0, regime); };
        auto measure = [&](double s) {
          const Step q = probe(s);
          if (event == 1) return q.theta - bound;
          return gap(T, q.theta, q.v);
        };
        double f_base = event == 1 ? last_theta - bound : gap(T, last_theta, last_v);
        if (f_base == 0.0 || (f_base > 0.0) == (f_end > 0.0))
          f_base = f_end != 0.0 ? -f_end : -1e-300;
        const double s = illinois(measure, base, end_offset, f_base, f_end, 1e-12 * dt);
        next = probe(s);
        h = s;
        clipped = false;
        t_new = R.t + h;
        sampled = true;
      }
      R.max_error = std::max(R.max_error, std::fabs(next.e_theta));
      R.substeps += 1;
      R.t = t_new;
      R.theta = next.theta;
      R.v = next.v;
      R.work = next.work;
      R.a = next.a;
      R.p = next.p;
      if (sampled) {
        if (T.track) track(R.t, R.theta, R.v);
        if (R.samples < T.capacity) {
          T.samples[3 * R.samples] = R.t;
          T.samples[3 * R.samples + 1] = R.theta;
          T.samples[3 * R.samples + 2] = R.v;
        }
        R.samples += 1;
      }
      if (event == 0) {
        if (T.with_contact) R.g_prev = g_n;
        const double grown = h * step_growth(err);
        R.h = std::min(clipped ? std::max(R.h, grown) : grown, h_max);
        continue;
      }
      R.events += 1;
      if (event == 1) {
        info[4] = R.t;
        info[5] = R.theta;
        status = kEndStop;
        break;
      }
      if (event == 2) {
        R.regime = R.regime == 1 ? 0 : 1;
        R.g_prev = 0.0;
        const Eval k = stage(T, R.theta, R.v, profile(T, R.t), R.regime);
        R.a = k.a;
        R.p = k.p;
      } else {
        const double energy = 0.5 * inertia_at(T, R.theta) * R.v * R.v;
        R.impact_total += energy;
        info[10] += 1.0;
        R.v = 0.0;
        R.g_prev = gap(T, R.theta, 0.0);
        R.locked = push(T, R.theta, R.t) >= 0.0;
        const Eval k = stage(T, R.theta, 0.0, profile(T, R.t), R.regime);
        R.a = k.a;
        R.p = k.p;
      }
      R.h = std::min(std::max(std::max(R.h, h), 1e-3 * dt), h_max);
    }
    if (status != kDone) return finish(status);
  } catch (const OutOfTable& error) {
    info[6] = R.t;
    info[7] = R.theta;
    info[8] = kModelFailed;
    info[9] = error.theta;
    return finish(kToleranceNotMet);
  }
  return finish(kDone);
}

// λ = Λ(θ) w at n crank angles: Λ a cubic spline of (rows × cols) operators on the grid
// breakpoints (cells + 1), coefficients (cells, 4, rows · cols) in ascending powers of
// θ − x_k; the interval of each θ as scipy's PPoly picks it (x_k ≤ θ < x_k+1, the last
// cell closed; θ already inside the grid). weights (n, cols), out (n, rows).
void exo_tab_products(const double* coefficients, const double* breakpoints, long cells,
                      long rows, long cols, long n, const double* theta, const double* weights,
                      double* out) {
  const double low = breakpoints[0];
  const double step = (breakpoints[cells] - low) / static_cast<double>(cells);
  const long size = rows * cols;
  for (long p = 0; p < n; ++p) {
    const double x = theta[p];
    long k = static_cast<long>((x - low) / step);
    k = std::min(std::max(k, 0L), cells - 1);
    while (k > 0 && x < breakpoints[k]) --k;
    while (k < cells - 1 && x >= breakpoints[k + 1]) ++k;
    const double s = x - breakpoints[k];
    const double* c = coefficients + 4 * size * k;
    const double* w = weights + cols * p;
    double* o = out + rows * p;
    for (long r = 0; r < rows; ++r) {
      double sum = 0.0;
      for (long j = 0; j < cols; ++j) {
        const long i = r * cols + j;
        sum += (c[i] + s * (c[size + i] + s * (c[2 * size + i] + s * c[3 * size + i]))) * w[j];
      }
      o[r] = sum;
    }
  }
}

// What the table needs beyond exo_tab_create: whether it has the contact channels (5, 6),
// its period [rad] (0: not periodic) and its joint Coulomb-friction channels (channel
// index and f_j [N·m] each).
void exo_tab_extend(void* handle, int with_contact, double period, const long* friction_channels,
                    const double* friction_coulomb, long n_friction) {
  Tabulated& T = *static_cast<Tabulated*>(handle);
  T.with_contact = with_contact != 0;
  T.period = period;
  T.friction_offsets.clear();
  T.friction_coulomb.clear();
  for (long j = 0; j < n_friction; ++j) {
    T.friction_offsets.push_back(4 * friction_channels[j]);
    T.friction_coulomb.push_back(friction_coulomb[j]);
  }
  mark_apart(T);
}

}  // extern "C"

namespace {

// What every sample of exo_tab_batch shares (read only while the workers run); the
// arrays are those of exo_tab_batch.
struct BatchJob {
  long samples;
  bool rigid;
  double tolerance;
  long max_substeps, max_evaluations;
  double dt;  // output step [s]
  long steps;
  const double* weights;  // (2·samples, basis) or null
  const double* basis_values;  // (basis, cells + 1)
  const double* basis_slopes;  // (basis, cells + 1)
  long basis;
  const double* dx;
  const double* params;
  double* out_theta;
  double* out_v;
  double* summary;
};

// Per-worker scratch rows: those of exo_tab_run that the batch does not return, and one
// passive channel's grid values and slopes.
struct Scratch {
  std::vector<double> work, impact, locked, y, m;
  Scratch(long width, long points)
      : work(width), impact(width), locked(width), y(points), m(points) {}
};

// out[i] = Σ_b w_b basis[b][i] over the grid points i (basis rows with w_b = 0 skipped).
void combine(const double* w, const double* basis, long count, long points, double* out) {
  std::fill(out, out + points, 0.0);
  for (long b = 0; b < count; ++b) {
    const double weight = w[b];
    if (weight == 0.0) continue;
    const double* row = basis + b * points;
    for (long i = 0; i < points; ++i) out[i] += weight * row[i];
  }
}

// Sample k's P(θ) and D(θ) cells into `coefficients` (T's table: channels 3 and 4): the
// grid values and spline slopes are the sample's weights on the basis functions'
// (twin/analysis/batch.py, _passive_basis), each cell's cubic built from them as scipy's
// CubicHermiteSpline does (the same operations).
void load_passive(const Tabulated& T, double* coefficients, const BatchJob& job, long k,
                  Scratch& scratch) {
  const long points = T.cells + 1;
  double* y = scratch.y.data();
  double* m = scratch.m.data();
  for (int channel = 0; channel < 2; ++channel) {  // P → channel 3, D → channel 4
    const double* w = job.weights + (2 * k + channel) * job.basis;
    combine(w, job.basis_values, job.basis, points, y);
    combine(w, job.basis_slopes, job.basis, points, m);
    for (long i = 0; i < T.cells; ++i) {
      double* c = coefficients + 4 * (T.channels * i) + 4 * (3 + channel);
      const double slope = (y[i + 1] - y[i]) / job.dx[i];
      const double t = (m[i] + m[i + 1] - 2 * slope) / job.dx[i];
      c[0] = y[i];
      c[1] = m[i];
      c[2] = (slope - m[i]) / job.dx[i] - t;
      c[3] = t / job.dx[i];
    }
  }
}

// Sample k of the batch on T (the worker's own table, whose writable coefficients are
// `coefficients`): its grid rows and summary row. Returns whether it failed (non-finite
// state or tolerance not met).
bool run_sample(Tabulated& T, double* coefficients, const BatchJob& job, long k,
                Scratch& scratch) {
  const double* p = job.params + 7 * k;
  if (job.weights != nullptr) load_passive(T, coefficients, job, k, scratch);
  T.viscous = p[0];
  T.coulomb = p[1];
  T.stiffness = p[2];
  T.damping = p[3];
  T.torque_scale = p[4];
  T.samples = nullptr;
  T.capacity = 0;
  T.rigid = job.rigid;
  T.tolerance = job.tolerance;
  T.max_substeps = job.max_substeps;
  T.max_evaluations = job.max_evaluations;
  T.run = Run();
  T.run.theta = p[5];
  T.run.v = p[6];
  T.knot_hint = 0;
  const long width = job.steps + 1;
  double* theta_row = job.out_theta + width * k;
  double* v_row = job.out_v + width * k;
  long completed = -1, events = 0;
  double info[12] = {0.0};
  const int code = exo_tab_run(&T, job.dt, job.steps, job.steps, theta_row, v_row,
                               scratch.work.data(), scratch.impact.data(),
                               scratch.locked.data(), &completed, &events, info);
  const Run& R = T.run;
  for (long n = std::max(completed + 1, 0L); n < width; ++n) {
    theta_row[n] = completed >= 0 ? theta_row[completed] : p[5];
    v_row[n] = 0.0;
  }
  double* out = job.summary + 12 * k;
  out[0] = code;
  out[1] = static_cast<double>(completed);
  out[2] = code == kEndStop ? info[4] : info[6];
  out[3] = code == kEndStop ? info[5] : info[7];
  out[4] = R.peak_speed;
  out[5] = R.peak_force;
  out[6] = R.theta_min;
  out[7] = R.theta_max;
  out[8] = R.max_error;
  out[9] = static_cast<double>(R.evaluations);
  out[10] = static_cast<double>(R.substeps);
  out[11] = info[8];
  return code == kNonFinite || code == kToleranceNotMet;
}

// One worker: the next sample not yet taken (`next`), until none is left. A sample's result
// does not depend on the worker or the order (each starts from a fresh run state).
// Returns the worker's failed samples.
long batch_worker(Tabulated& T, double* coefficients, const BatchJob& job,
                  std::atomic<long>& next) {
  T.coefficients = coefficients;
  Scratch scratch(job.steps + 1, T.cells + 1);
  long failed = 0;
  for (long k = next.fetch_add(1); k < job.samples; k = next.fetch_add(1))
    failed += run_sample(T, coefficients, job, k, scratch) ? 1 : 0;
  return failed;
}

}  // namespace

extern "C" {

// The loop for `samples` parameter samples of one table, on `workers` threads (the calling
// thread included; ≤ 1: one after the other on it). Each worker takes the next sample not
// yet run and runs it on its own copy of the table, so the results do not depend on the
// number of workers.
//
// coefficients: the (cells, channels, 4) table the handle runs on, writable (its P and D
//   channels are overwritten per sample when `passive` is given; the handle is pointed at it).
// weights: null (the table's own P, D), or (2·samples, basis): the weights of P(θ) (row 2s)
//   and D(θ) (row 2s + 1) of each sample on `basis` functions whose grid values and spline
//   slopes are basis_values and basis_slopes, (basis, cells + 1) each; a sample's values and
//   slopes are those combinations, each cell's cubic built from them as scipy's
//   CubicHermiteSpline does (the same operations), with dx (cells) the grid steps.
// params: (samples, 7): crank viscous b, Coulomb f_c, contact k, contact c, motor-torque
//   scale, θ0, θ̇0.
// out_theta, out_v: (samples, steps + 1) grid states; after an end stop the last grid state
//   is repeated with θ̇ = 0.
// summary: (samples, 12): status, last grid index reached, stop time, stop θ, peak |θ̇|,
//   peak fingertip force, θ min, θ max, max local error, evaluations, sub-steps, fail
//   reason (with fail time and θ in stop time / stop θ).
// Returns the number of samples that failed (status kNonFinite or kToleranceNotMet).
long exo_tab_batch(void* handle, double* coefficients, long samples, int rigid, double tolerance,
                   long max_substeps, long max_evaluations, double dt, long steps,
                   const double* weights, const double* basis_values,
                   const double* basis_slopes, long basis, const double* dx,
                   const double* params, double* out_theta, double* out_v, double* summary,
                   long workers) {
  Tabulated& T = *static_cast<Tabulated*>(handle);
  T.track = true;
  T.grid_work = false;  // the batch returns θ and θ̇ only
  const BatchJob job{samples, rigid != 0, tolerance,    max_substeps, max_evaluations,
                     dt,      steps,      weights,      basis_values, basis_slopes,
                     basis,   dx,         params,       out_theta,    out_v,
                     summary};
  std::atomic<long> next{0};
  const long helpers = std::max(0L, std::min(workers, samples) - 1);
  const std::size_t size = static_cast<std::size_t>(4 * T.channels * T.cells);
  // every helper: a copy of the table with its own coefficients (P, D rewritten per sample)
  std::vector<std::vector<double>> tables(helpers,
                                          std::vector<double>(coefficients, coefficients + size));
  std::vector<Tabulated> copies(helpers, T);
  std::vector<long> failures(helpers, 0);
  std::vector<std::thread> threads;
  for (long i = 0; i < helpers; ++i) {
    try {
      threads.emplace_back(
          [&, i] { failures[i] = batch_worker(copies[i], tables[i].data(), job, next); });
    } catch (const std::system_error&) {
      break;  // no more threads: the others (and this one) take the remaining samples
    }
  }
  long failed = batch_worker(T, coefficients, job, next);
  for (std::thread& thread : threads) thread.join();
  for (long count : failures) failed += count;
  T.track = false;
  T.grid_work = true;
  T.torque_scale = 1.0;
  return failed;
}

// Test entry point (tests/test_compiled_laws.py checks the compiled laws against
// tests/_oracles.py through it; the loop never calls it). At (θ [rad], θ̇ [rad/s], τ_m [N·m])
// in `regime` (−1 decide from the state, 0 contact off, 1 contact on) and time t [s]:
// out = {θ̈ [rad/s²], power θ̇ (τ_m − loads) [W], gap [m] (−1 without contact), τ_m(t) [N·m]}.
// Returns 0, or 1 when θ is outside the table (out untouched).
int exo_tab_probe(void* handle, double theta, double v, double tau, int regime, double t,
                  double* out) {
  Tabulated& T = *static_cast<Tabulated*>(handle);
  try {
    const Eval e = stage(T, theta, v, tau, regime);
    out[0] = e.a;
    out[1] = e.p;
  } catch (const OutOfTable&) {
    return 1;
  }
  out[2] = gap(T, theta, v);
  out[3] = profile(T, t);
  return 0;
}

}  // extern "C"

