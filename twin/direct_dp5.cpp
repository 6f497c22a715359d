// The whole direct loop, compiled: error-controlled integration of the reduced model with
// the loop closed at every stage (loaded by twin/native.py, driven by twin/direct_compiled.py).
//
// The same algorithm as twin/integrator.py, statement for statement (and as
// twin/tabulated_rk4.cpp): Dormand–Prince 5(4) with FSAL on (θ, θ̇, W), adaptive sub-steps
// not tied to the output grid (local error below tolerance · h; grid rows from the
// continuous extension of dp5_core.hpp, each row one whole evaluation at its dense-output
// angle that also serves the row's event check), sub-steps ending exactly at
// torque-profile breakpoints, penalty-contact events located by Illinois regula falsi (each
// side integrated in its own regime), the rigid stop of an isometric hold (plastic impact,
// lock, release located on τ_m(t)), end stops as events at the reachable range, and a work
// limit. The right-hand side is the direct one of twin/simulate.py: the θ-terms of
// exo_chain_terms (closed_chain.cpp: Gauss-Newton closure warm-started by the second-order
// predictor from the previous stage, B, exact dB/dθ, CRBA, RNEA) with the same one-entry
// cache and branch fallback as ReducedDynamics.theta_terms, and the built-in load laws of
// ReducedDynamics.acceleration_from_terms in the same order of operations (crank friction,
// URDF joint damping and friction, the passive finger, the elastic object). Every grid row
// keeps the whole θ-terms buffer, the output acceleration and the potential energy, so the
// trajectory's outputs need no closure in Python. tests/test_direct_compiled.py checks it
// against the Python loop.
//
// Units: SI throughout (rad, rad/s, s, N·m, m, J).

#include <algorithm>
#include <cmath>
#include <functional>
#include <limits>
#include <vector>

#include "dp5_core.hpp"
#include "fast_tanh.hpp"

extern "C" {
int exo_chain_terms(void* handle, double theta, const double* guess, double tolerance,
                    int max_iterations, double* out);
void exo_chain_forget(void* handle);
void exo_chain_light(void* handle, int on);
double exo_chain_potential(void* handle, const double* q);
}

namespace {

enum Status : int {
  kDone = 0,
  kEndStop = 1,         // the crank reached the reachable range (stop time/θ in info)
  kNonFinite = 2,       // a non-finite state appeared (time in info)
  kToleranceNotMet = 3, // the work limit was hit (time, θ and reason code in info)
  kNeedPython = 4,      // the closure's normal matrix was singular: the Python path decides
};

enum Reason : int { kSubsteps = 1, kEvaluations = 2, kShortStep = 3, kModelFailed = 4 };

// exo_chain_terms status codes (closed_chain.cpp)
enum ChainStatus : int { kOk = 0, kNotConverged = 1, kSingular = 2, kLimit = 3 };

// A ClosureFailed of the Python twin: kind 1 outside the reachable range, 2 a joint limit
// (slot, value), 3 Gauss-Newton did not converge (residual).
struct StageFailed {
  double theta;
  int kind;
  double residual, slot, value;
};

struct Singular {
  double theta;
};

using namespace exo_dp5;  // the tableau, its continuous extension, the step limits
constexpr double kPredictorReach = 0.05;  // rad (dynamics._PREDICTOR_REACH)

struct Passive {
  int kind;  // 0 ExponentialPassive (k, α, d), 1 DoubleExponentialPassive (A..F, d)
  int q_index, v_index;
  double p[7];
};

struct Run {
  bool started = false;
  long n = 0;  // grid index reached
  double t = 0.0, theta = 0.0, v = 0.0, work = 0.0, a = 0.0, p = 0.0, h = 0.0;
  int regime = -1;  // −1 no contact, 0 off, 1 on (penalty); rigid runs always pass 0
  double g_prev = 0.0;
  bool locked = false;
  double impact_total = 0.0;
  std::size_t bp_index = 0;
  long events = 0, substeps = 0, rejected = 0, evaluations = 0, jumps = 0, impacts = 0;
  long attempts = 0;  // sub-steps tried since the last grid row (max_substeps)
  long closures = 0;
  double max_error = 0.0;
};

struct Direct {
  void* chain = nullptr;
  int nq = 0, nv = 0, rows = 0, size = 0;
  int off_b = 0, off_scalars = 0, off_tip = 0, off_lever = 0, off_payload = 0;
  double low = 0.0, high = 0.0;  // reachable range [rad] (may be infinite)
  double closure_tolerance = 1e-10;
  // the mechanism's continuation table (Mechanism._branch_guess)
  std::vector<double> sweep_thetas, sweep_q;
  double sweep_step = 0.02;
  bool periodic = false;          // a fully rotating crank: the table covers one turn
  double reference_angle = 0.0;   // [rad], start of the table's turn
  std::vector<double> winding;    // q(θ + 2π) − q(θ) (nq)
  double sweep_low = 0.0, sweep_high = 0.0;
  // one-entry cache of θ-terms (ReducedDynamics._last)
  bool has_last = false;
  bool last_full = false;  // the cached buffer is a whole one (not a light stage's)
  bool want_full = false;  // the next closure is a whole evaluation (a stage at a grid row)
  bool full_next = false;  // the sub-step being tried ends on a grid row or a sample
  double last_theta = 0.0;
  std::vector<double> last, work_buffer, guess, full;
  // load laws
  double viscous = 0.0, coulomb = 0.0, epsilon = 0.05, inverse_epsilon = 20.0;
  std::vector<double> joint_damping;  // nv
  bool has_joint_damping = false;
  std::vector<int> friction_index;
  std::vector<double> friction_coulomb;
  std::vector<Passive> passive;
  int contact = 0;  // 0 none, 1 elastic cylinder, 2 isometric hold (rigid)
  double center_x = 0.0, center_z = 0.0, radius = 0.0, stiffness = 0.0, damping = 0.0;
  double hold_angle = 0.0, hold_reach = 0.0, hold_normal[3] = {0, 0, 0};
  // τ_m(t)
  std::vector<double> knot_times, knot_torques;
  std::vector<double> breakpoints;
  // run settings
  double tolerance = 1e-8;
  long max_substeps = 20000, max_evaluations = 20000000;
  Run run;
  // outputs per grid row and per sub-step sample
  std::vector<double> row_state;   // θ, θ̇, W, impact loss, locked, θ̈, θ̈ free, V (8 per row)
  std::vector<double> row_terms;   // size per row
  std::vector<double> sample_state;  // t, θ, θ̇, θ̈ (4 per sample)
  std::vector<double> sample_terms;  // size per sample
};

// Mechanism._branch_guess (a non-periodic branch: no winding).
const double* branch_guess(Direct& D, double theta) {
  if (!(D.sweep_low - 1e-9 <= theta && theta <= D.sweep_high + 1e-9))
    throw StageFailed{theta, 1, NAN, 0.0, 0.0};
  long turns = 0;
  if (D.periodic) {  // Mechanism._periodic_shift
    turns = static_cast<long>(std::floor((theta - D.reference_angle) / (2.0 * M_PI)));
    theta = theta - turns * (2.0 * M_PI);
  }
  const long count = static_cast<long>(D.sweep_thetas.size());
  long index = static_cast<long>(std::nearbyint((theta - D.sweep_thetas[0]) / D.sweep_step));
  index = std::min(std::max(index, 0L), count - 1);
  if (std::fabs(D.sweep_thetas[index] - theta) > D.sweep_step) {
    double best = std::numeric_limits<double>::infinity();
    for (long k = 0; k < count; ++k) {
      const double distance = std::fabs(D.sweep_thetas[k] - theta);
      if (distance < best) {
        best = distance;
        index = k;
      }
    }
  }
  const double* q = D.sweep_q.data() + D.nq * index;
  std::copy(q, q + D.nq, D.guess.begin());
  if (turns != 0)  // Mechanism.wind
    for (int k = 0; k < D.nq; ++k) D.guess[k] = q[k] + turns * D.winding[k];
  return D.guess.data();
}

// ReducedDynamics.theta_terms on the compiled stage: the buffer of exo_chain_terms at θ.
const double* terms(Direct& D, double theta) {
  if (D.has_last && D.last_theta == theta) return D.last.data();
  if (!(D.low - 1e-9 <= theta && theta <= D.high + 1e-9))
    throw StageFailed{theta, 1, NAN, 0.0, 0.0};
  double* out = D.work_buffer.data();
  const bool whole = D.want_full;
  if (whole) exo_chain_light(D.chain, 0);
  struct Relight {  // back to light stages however this returns
    void* chain;
    bool on;
    ~Relight() {
      if (on) exo_chain_light(chain, 1);
    }
  } relight{D.chain, whole};
  int code = -1;
  if (D.has_last && std::fabs(theta - D.last_theta) <= kPredictorReach) {
    D.run.closures += 1;
    code = exo_chain_terms(D.chain, theta, nullptr, D.closure_tolerance, 30, out);
  }
  if (code != kOk) {
    const double* guess = branch_guess(D, theta);
    D.run.closures += 1;
    code = exo_chain_terms(D.chain, theta, guess, D.closure_tolerance, 30, out);
    const double* payload = out + D.off_payload;
    if (code == kLimit) throw StageFailed{theta, 2, payload[0], payload[1], payload[2]};
    if (code == kNotConverged) throw StageFailed{theta, 3, payload[0], 0.0, 0.0};
    if (code != kOk) throw Singular{theta};
  }
  D.last.swap(D.work_buffer);
  D.last_theta = theta;
  D.has_last = true;
  D.last_full = whole;
  return D.last.data();
}

// The whole θ-terms buffer at θ (the outputs' rows): one whole evaluation closed from the
// chain's predictor when θ is new, the cache when the last stage was already whole at θ.
const double* full_terms(Direct& D, double theta) {
  if (!(D.has_last && D.last_theta == theta)) {
    D.want_full = true;
    struct Reset {
      Direct& D;
      ~Reset() { D.want_full = false; }
    } reset{D};
    return terms(D, theta);
  }
  const double* o = terms(D, theta);
  if (D.last_full) return o;  // the step's last stage was already a whole evaluation
  exo_chain_light(D.chain, 0);
  const int code = exo_chain_terms(D.chain, theta, o, D.closure_tolerance, 30, D.full.data());
  exo_chain_light(D.chain, 1);
  if (code != kOk) throw Singular{theta};
  return D.full.data();
}

// ContactModel.normal_kinematics of the elastic cylinder: (δ [m], dδ/dθ [m/rad]).
void elastic_kinematics(const Direct& D, const double* o, double* depth, double* slope) {
  const double* tip = o + D.off_tip;
  const double* lever = o + D.off_lever;
  const double dx = tip[0] - D.center_x, dz = tip[2] - D.center_z;
  const double distance = std::hypot(dx, dz);
  *depth = D.radius - distance;
  *slope = -(dx * lever[0] + dz * lever[2]) / std::max(distance, 1e-12);
}

// ReducedDynamics.acceleration_from_terms; regime −1 decide from the state, 0 off, 1 on.
double acceleration(const Direct& D, const double* o, double v, double tau, int regime) {
  const double* B = o + D.off_b;
  double load = D.viscous * v + D.coulomb * exo_tanh(v / D.epsilon);
  if (D.has_joint_damping) {
    double damping = 0.0;
    for (int j = 0; j < D.nv; ++j) damping += D.joint_damping[j] * (B[j] * B[j]);
    load += damping * v;
  }
  if (!D.friction_index.empty()) {
    const double scale = D.inverse_epsilon * v;
    for (std::size_t k = 0; k < D.friction_index.size(); ++k) {
      const double b = B[D.friction_index[k]];
      load += b * D.friction_coulomb[k] * exo_tanh(b * scale);
    }
  }
  for (const Passive& model : D.passive) {
    const double angle = o[model.q_index];
    const double direction = B[model.v_index];
    const double rate = direction * v;
    const double* p = model.p;
    double torque;
    if (model.kind == 0) {
      torque = p[0] * (std::exp(p[1] * angle) - 1.0) + p[2] * rate;
    } else {
      const double moment = p[0] * (std::exp(-p[1] * (angle - p[4])) - 1.0) -
                            p[2] * (std::exp(p[3] * (angle - p[5])) - 1.0);
      torque = p[6] * rate - moment;
    }
    load += direction * torque;
  }
  if (D.contact == 1 && regime != 0) {
    double depth, slope;
    elastic_kinematics(D, o, &depth, &slope);
    const double force = D.stiffness * depth + D.damping * slope * v;
    if (regime == 1 || (depth > 0.0 && force > 0.0)) load += force * slope;
  }
  const double* s = o + D.off_scalars;  // residual, I_eff, Γ, G
  const double projection = s[2] * v * v + s[3];
  return (tau - load - projection) / s[1];
}

struct Eval {
  double a, p;
};

// simulate._run_direct's stage: θ̈ and the power of the non-conservative loads.
Eval stage(Direct& D, double theta, double v, double tau, int regime) {
  D.run.evaluations += 1;
  const double* o = terms(D, theta);
  const double accel = acceleration(D, o, v, tau, regime < 0 ? -1 : regime);
  const double* s = o + D.off_scalars;
  const double net = s[1] * accel + s[2] * v * v + s[3];
  return {accel, net * v};
}

// Contact gap g(θ, θ̇) [m]: contact iff g > 0 (the elastic object's ContactModel.gap, the
// hold's crank_depth).
double gap(Direct& D, double theta, double v) {
  if (D.contact == 2) return (theta - D.hold_angle) * D.hold_reach;
  const double* o = terms(D, theta);
  const double* tip = o + D.off_tip;
  const double* lever = o + D.off_lever;
  const double dx = tip[0] - D.center_x, dz = tip[2] - D.center_z;
  const double distance = std::hypot(dx, dz);
  const double scale = -1.0 / std::max(distance, 1e-12);
  const double depth = D.radius - distance;
  const double slope = dx * scale * lever[0] + 0.0 * lever[1] + dz * scale * lever[2];
  if (D.stiffness <= 0.0) return depth;
  return std::min(depth, depth + D.damping / D.stiffness * (slope * v));
}

// dδ/dθ of the rigid stop at θ [m/rad] (IsometricHold.normal_kinematics).
double hold_slope(Direct& D, double theta) {
  const double* lever = terms(D, theta) + D.off_lever;
  return lever[0] * D.hold_normal[0] + lever[1] * D.hold_normal[1] +
         lever[2] * D.hold_normal[2];
}

double inertia_at(Direct& D, double theta) { return terms(D, theta)[D.off_scalars + 1]; }

// τ_m(t) [N·m] from the knots (np.interp with zero outside; ties take the right value).
double profile(const Direct& D, double t) {
  const std::vector<double>& x = D.knot_times;
  if (x.empty() || t < x.front() || t > x.back()) return 0.0;
  const long j = static_cast<long>(std::upper_bound(x.begin(), x.end(), t) - x.begin()) - 1;
  if (j >= static_cast<long>(x.size()) - 1) return D.knot_torques.back();
  const double slope = (D.knot_torques[j + 1] - D.knot_torques[j]) / (x[j + 1] - x[j]);
  return slope * (t - x[j]) + D.knot_torques[j];
}

struct Step {
  double theta, v, work, a, p, e_theta, e_v;
  Stages k_theta, k_v, k_work;  // for the continuous extension (dp5_core.hpp)
};

Step dp5(Direct& T, double t, double theta, double v, double work, double h, double a1,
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
  // the FSAL stage of a sub-step that ends on the grid is the row's θ: a whole evaluation
  T.want_full = T.full_next;
  const Eval k7 = stage(T, out.theta, out.v, profile(T, t + h), regime);
  T.want_full = false;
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

// integrate's push: free crank acceleration towards the rigid stop at θ̇ = 0 (≥ 0: held).
double push(Direct& D, double theta, double t) {
  const double accel = stage(D, theta, 0.0, profile(D, t), 0).a;
  return hold_slope(D, theta) >= 0.0 ? accel : -accel;
}

void store_error(const StageFailed& error, double* info) {
  info[12] = error.kind;
  info[13] = error.residual;
  info[14] = error.slot;
  info[15] = error.value;
  info[16] = error.theta;
}

}  // namespace

extern "C" {

// chain: an exo_chain_create handle. Layout of its buffer: nq, nv, rows (3·n_loops).
// low/high: the reachable range [rad]; sweep: the continuation table (n_sweep angles [rad],
// n_sweep × nq configurations, uniform step [rad]). Loads: crank friction (b, f_c, ε), URDF
// joint damping (nv) and friction (n_friction pairs of velocity index, f_j), passive laws
// (n_passive × 10: kind, q index, v index, 7 parameters), the contact (kind 0 none,
// 1 elastic: cx, cz, r, k, c; 2 hold: θ_hold, |J_ce B|_hold, normal (3) — contact_params
// holds 8 numbers in that order), τ_m(t) knots and breakpoints; a periodic branch (flag, the
// reference angle [rad] where the table's turn starts, the winding q(θ + 2π) − q(θ), nq).
void* exo_direct_create(void* chain, int nq, int nv, int rows, double low, double high,
                        double closure_tolerance, const double* sweep_thetas,
                        const double* sweep_q, long n_sweep, double sweep_step, double viscous,
                        double coulomb, double epsilon, const double* joint_damping,
                        const int* friction_index, const double* friction_coulomb,
                        int n_friction, const double* passive, int n_passive, int contact,
                        const double* contact_params, const double* knot_times,
                        const double* knot_torques, long n_knots, const double* breakpoints,
                        long n_breakpoints, int periodic, double reference_angle,
                        const double* winding) {
  Direct* D = new Direct;
  D->chain = chain;
  D->nq = nq;
  D->nv = nv;
  D->rows = rows;
  D->off_b = nq;
  D->off_scalars = nq + 2 * nv + rows * nv + nv * nv;
  D->off_tip = D->off_scalars + 4;
  D->off_lever = D->off_tip + 3;
  D->off_payload = D->off_lever + 3 + 5 * nv;
  D->size = D->off_payload + 3;
  D->low = low;
  D->high = high;
  D->closure_tolerance = closure_tolerance;
  D->sweep_thetas.assign(sweep_thetas, sweep_thetas + n_sweep);
  D->sweep_q.assign(sweep_q, sweep_q + n_sweep * nq);
  D->sweep_step = sweep_step;
  D->periodic = periodic != 0;
  D->reference_angle = reference_angle;
  D->winding.assign(winding, winding + nq);
  // the range _branch_guess checks against is the reachable range
  D->sweep_low = low;
  D->sweep_high = high;
  D->last.assign(D->size, 0.0);
  D->work_buffer.assign(D->size, 0.0);
  D->guess.assign(nq, 0.0);
  D->full.assign(D->size, 0.0);
  D->viscous = viscous;
  D->coulomb = coulomb;
  D->epsilon = epsilon;
  D->inverse_epsilon = 1.0 / epsilon;
  D->joint_damping.assign(joint_damping, joint_damping + nv);
  for (int j = 0; j < nv; ++j)
    if (D->joint_damping[j] != 0.0) D->has_joint_damping = true;
  D->friction_index.assign(friction_index, friction_index + n_friction);
  D->friction_coulomb.assign(friction_coulomb, friction_coulomb + n_friction);
  for (int k = 0; k < n_passive; ++k) {
    const double* row = passive + 10 * k;
    Passive model;
    model.kind = static_cast<int>(row[0]);
    model.q_index = static_cast<int>(row[1]);
    model.v_index = static_cast<int>(row[2]);
    for (int i = 0; i < 7; ++i) model.p[i] = row[3 + i];
    D->passive.push_back(model);
  }
  D->contact = contact;
  if (contact == 1) {
    D->center_x = contact_params[0];
    D->center_z = contact_params[1];
    D->radius = contact_params[2];
    D->stiffness = contact_params[3];
    D->damping = contact_params[4];
  } else if (contact == 2) {
    D->hold_angle = contact_params[0];
    D->hold_reach = contact_params[1];
    for (int i = 0; i < 3; ++i) D->hold_normal[i] = contact_params[2 + i];
  }
  D->knot_times.assign(knot_times, knot_times + n_knots);
  D->knot_torques.assign(knot_torques, knot_torques + n_knots);
  D->breakpoints.assign(breakpoints, breakpoints + n_breakpoints);
  std::sort(D->breakpoints.begin(), D->breakpoints.end());
  return D;
}

void exo_direct_destroy(void* handle) { delete static_cast<Direct*>(handle); }

// Settings of the next run (and a reset, as ReducedDynamics.reset): tolerance [rad/s], work
// limits, the initial state θ0 [rad], θ̇0 [rad/s].
void exo_direct_configure(void* handle, double tolerance, long max_substeps,
                          long max_evaluations, double theta0, double theta_dot0) {
  Direct& D = *static_cast<Direct*>(handle);
  D.tolerance = tolerance;
  D.max_substeps = max_substeps;
  D.max_evaluations = max_evaluations;
  D.run = Run();
  D.run.theta = theta0;
  D.run.v = theta_dot0;
  D.has_last = false;
  D.last_full = D.want_full = D.full_next = false;
  exo_chain_forget(D.chain);
  D.row_state.clear();
  D.row_terms.clear();
  D.sample_state.clear();
  D.sample_terms.clear();
}

// Counts of what the run stored: grid rows, sub-step samples, θ-terms buffer size.
void exo_direct_counts(void* handle, long* rows, long* samples, long* size) {
  const Direct& D = *static_cast<Direct*>(handle);
  *rows = static_cast<long>(D.row_state.size() / 8);
  *samples = static_cast<long>(D.sample_state.size() / 4);
  *size = D.size;
}

// Copy the stored rows (rows × 8: θ, θ̇, W, impact loss, locked, θ̈, θ̈ at θ̇ = 0 without
// the contact (locked rows; NaN otherwise), potential energy), their θ-terms buffers,
// the samples (samples × 4: t, θ, θ̇, θ̈) and their buffers.
void exo_direct_copy(void* handle, double* row_state, double* row_terms, double* sample_state,
                     double* sample_terms) {
  const Direct& D = *static_cast<Direct*>(handle);
  std::copy(D.row_state.begin(), D.row_state.end(), row_state);
  std::copy(D.row_terms.begin(), D.row_terms.end(), row_terms);
  std::copy(D.sample_state.begin(), D.sample_state.end(), sample_state);
  std::copy(D.sample_terms.begin(), D.sample_terms.end(), sample_terms);
}

// Integrate output steps up to grid index n_end (of `steps`, width dt), continuing the
// configured run. *completed is the last grid index reached, *events the contact events.
// info (in/out, 20 doubles): substeps, rejected, evaluations, max local error, stop time,
// stop θ, fail time, fail θ, fail reason, fail stage θ, impacts, samples, the stage failure
// (kind, residual, slot, value, θ), jumps, closures, rows. Returns a Status.
int exo_direct_run(void* handle, double dt, long steps, long n_end, long* completed,
                   long* events, double* info) {
  Direct& D = *static_cast<Direct*>(handle);
  Run& R = D.run;
  const double low = D.low, high = D.high, h_min = kHMin * dt, h_max = kHMax * dt;
  const double near = 1e-12 * dt, t_end = static_cast<double>(steps) * dt;
  const bool rigid = D.contact == 2;
  const bool with_contact = D.contact != 0;
  int status = kDone;
  auto keep = [&](std::vector<double>& into, const double* o) {
    into.insert(into.end(), o, o + D.size);
  };
  // grid row R.n at (θ, θ̇, W): the whole θ-terms there, θ̈, the potential energy
  auto record = [&](double theta, double v, double work) {
    const double* o = full_terms(D, theta);
    const double tau = profile(D, static_cast<double>(R.n) * dt);
    const double accel = R.locked ? 0.0 : acceleration(D, o, v, tau, -1);
    const double free = R.locked ? acceleration(D, o, 0.0, tau, 0) : NAN;
    const double potential = exo_chain_potential(D.chain, o);
    const double row[8] = {theta, v, work, R.impact_total, R.locked ? 1.0 : 0.0,
                           accel, free, potential};
    D.row_state.insert(D.row_state.end(), row, row + 8);
    keep(D.row_terms, o);
    *completed = R.n;
  };
  auto sample = [&]() {
    const double* o = full_terms(D, R.theta);
    const double accel = acceleration(D, o, R.v, profile(D, R.t), -1);
    const double row[4] = {R.t, R.theta, R.v, accel};
    D.sample_state.insert(D.sample_state.end(), row, row + 4);
    keep(D.sample_terms, o);
  };
  exo_chain_light(D.chain, 1);
  auto finish = [&](int code) {
    exo_chain_light(D.chain, 0);  // the chain serves ReducedDynamics.theta_terms again
    info[0] = static_cast<double>(R.substeps);
    info[1] = static_cast<double>(R.rejected);
    info[2] = static_cast<double>(R.evaluations);
    info[3] = R.max_error;
    info[10] = static_cast<double>(R.impacts);
    info[11] = static_cast<double>(D.sample_state.size() / 4);
    info[17] = static_cast<double>(R.jumps);
    info[18] = static_cast<double>(R.closures);
    info[19] = static_cast<double>(D.row_state.size() / 8);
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
      if (with_contact) {
        R.g_prev = gap(D, R.theta, R.v);
        if (rigid) {
          R.regime = 0;
          if (R.g_prev > 0.0) {
            const double energy = 0.5 * inertia_at(D, R.theta) * R.v * R.v;
            if (energy != 0.0) {
              R.impact_total += energy;
              R.impacts += 1;
            }
            R.v = 0.0;
            R.locked = push(D, R.theta, 0.0) >= 0.0;
            R.g_prev = gap(D, R.theta, 0.0);  // the real gap: see the lock test
          }
        } else {
          R.regime = R.g_prev > 0.0 ? 1 : 0;
        }
      }
      const Eval first = stage(D, R.theta, R.v, profile(D, 0.0), R.regime);
      R.a = first.a;
      R.p = first.p;
      R.h = dt;
      R.n = 0;
      R.t = 0.0;
      D.row_state.reserve(8 * (steps + 1));
      D.row_terms.reserve(static_cast<std::size_t>(D.size) * (steps + 1));
      record(R.theta, R.v, R.work);
    }
    const std::vector<double>& bp = D.breakpoints;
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
        if (push(D, R.theta, seg_end) >= 0.0) {
          R.t = seg_end;
          continue;
        }
        const double p_start = push(D, R.theta, R.t);
        const double theta = R.theta;
        R.t = illinois([&](double s) { return push(D, theta, s); }, R.t, seg_end,
                       p_start != 0.0 ? p_start : 1e-300, push(D, R.theta, seg_end),
                       1e-13 * dt);
        R.locked = false;
        R.v = 0.0;
        R.g_prev = gap(D, R.theta, 0.0);
        R.events += 1;
        const Eval k = stage(D, R.theta, 0.0, profile(D, R.t), R.regime);
        R.a = k.a;
        R.p = k.p;
        continue;
      }
      R.attempts += 1;
      if (R.attempts > D.max_substeps) return fail(kSubsteps, NAN);
      if (R.evaluations > D.max_evaluations) return fail(kEvaluations, NAN);
      const double remaining = hard - R.t;
      const double rung = step_rung(R.h, dt);
      bool clipped = rung >= remaining;
      double h = clipped ? remaining : rung;
      double t_new = clipped ? hard : R.t + h;
      Step next;
      try {
        // the FSAL stage is a whole evaluation when the sub-step's end is a row or a sample
        D.full_next = t_new <= t_next + near;
        next = dp5(D, R.t, R.theta, R.v, R.work, h, R.a, R.p, R.regime);
        D.full_next = false;
      } catch (const StageFailed& error) {
        D.full_next = false;
        D.want_full = false;
        const double bad = error.theta;
        const bool at_end = bad >= high - kStopZone || bad <= low + kStopZone;
        if (at_end && (std::min(high - R.theta, R.theta - low) <= kStopReach || h <= h_min)) {
          store_error(error, info);
          info[4] = R.t;
          info[5] = R.theta;
          status = kEndStop;
          break;
        }
        if (h <= h_min) {
          store_error(error, info);
          return fail(kModelFailed, bad);
        }
        R.h = 0.25 * h;
        R.rejected += 1;
        continue;
      }
      const double scale = D.tolerance * h;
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
            D.tolerance * dt)
          return fail(kShortStep, NAN);
        R.jumps += 1;
      }
      // accepted. Grid rows inside the sub-step come from its continuous extension, each
      // checked for an event before it is written (one whole evaluation at the row's θ
      // serves the gap and the row), then the sub-step's end; an event is located between
      // the last state without one (start or row) and the first with one.
      // event: 0 none, 1 end, 2 contact, 3 lock
      bool sampled = t_new < t_next - near;  // no grid row in the sub-step
      int event = 0;
      double base = 0.0, end_offset = h, f_end = 0.0, bound = high;
      double last_theta = R.theta, last_v = R.v;
      double g_n = 0.0;
      // the sub-step's continuous extension (dp5_core.hpp), built once for its grid rows
      const Dense d_theta(R.theta, next.theta, next.k_theta, h);
      const Dense d_v(R.v, next.v, next.k_v, h);
      const Dense d_work(R.work, next.work, next.k_work, h);
      while (R.n < steps && static_cast<double>(R.n + 1) * dt < t_new - near) {
        const double t_row = static_cast<double>(R.n + 1) * dt;
        const double sigma = (t_row - R.t) / h;
        const double th_r = d_theta.at(sigma);
        const double v_r = d_v.at(sigma);
        if (th_r > high || th_r < low) {
          event = 1;
          end_offset = t_row - R.t;
          bound = th_r > high ? high : low;
          f_end = th_r - bound;
        } else if (with_contact) {
          full_terms(D, th_r);  // the row's evaluation, cached for the gap and the row
          const double g_r = gap(D, th_r, v_r);
          if (rigid) {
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
        record(th_r, v_r, d_work.at(sigma));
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
        } else if (with_contact) {
          g_n = gap(D, next.theta, next.v);
          if (rigid) {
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
        auto probe = [&](double s) { return dp5(D, t0, th0, v0, w0, s, a0, p0, regime); };
        auto measure = [&](double s) {
          const Step q = probe(s);
          if (event == 1) return q.theta - bound;
          return gap(D, q.theta, q.v);
        };
        double f_base = event == 1 ? last_theta - bound : gap(D, last_theta, last_v);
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
      if (sampled) sample();
      if (event == 0) {
        if (with_contact) R.g_prev = g_n;
        const double grown = h * step_growth(err);
        R.h = std::min(clipped ? std::max(R.h, grown) : grown, h_max);
        continue;
      }
      R.events += 1;
      if (event == 1) {
        info[12] = 0.0;  // reached the boundary without a stage failure
        info[4] = R.t;
        info[5] = R.theta;
        status = kEndStop;
        break;
      }
      if (event == 2) {
        R.regime = R.regime == 1 ? 0 : 1;
        R.g_prev = 0.0;
        const Eval k = stage(D, R.theta, R.v, profile(D, R.t), R.regime);
        R.a = k.a;
        R.p = k.p;
      } else {
        const double energy = 0.5 * inertia_at(D, R.theta) * R.v * R.v;
        R.impact_total += energy;
        R.impacts += 1;
        R.v = 0.0;
        R.g_prev = gap(D, R.theta, 0.0);
        R.locked = push(D, R.theta, R.t) >= 0.0;
        const Eval k = stage(D, R.theta, 0.0, profile(D, R.t), R.regime);
        R.a = k.a;
        R.p = k.p;
      }
      R.h = std::min(std::max(std::max(R.h, h), 1e-3 * dt), h_max);
    }
    if (status != kDone) return finish(status);
  } catch (const StageFailed& error) {
    store_error(error, info);
    info[6] = R.t;
    info[7] = R.theta;
    info[8] = kModelFailed;
    info[9] = error.theta;
    return finish(kToleranceNotMet);
  } catch (const Singular& error) {
    info[6] = R.t;
    info[9] = error.theta;
    return finish(kNeedPython);
  }
  return finish(kDone);
}

}  // extern "C"
