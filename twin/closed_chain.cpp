// One θ-terms evaluation of a one-DoF closed chain, compiled against Pinocchio's C++ API.
//
// The Python twin (twin/dynamics.py) evaluates, at every integrator stage, the closure
// Φ(q) = 0 by Gauss-Newton, the motion direction B, its exact derivative dB/dθ and the
// reduced inertia, velocity and gravity terms. Each of those is a handful of Pinocchio calls
// wrapped in Python; this file does the same sequence of Pinocchio algorithms in one C call
// (loaded with ctypes by twin/native.py), so a stage costs what Pinocchio costs.
//
// The model is rebuilt here from the numbers of the Python pin.Model (joint types, axes,
// placements, inertias), so both sides compute on the same model; tests/test_native.py
// checks every output against the Python implementation.
//
// Units: SI throughout (rad, m, kg, N·m, m/s²).

#include <pinocchio/multibody.hpp>
#include <pinocchio/algorithm/crba.hpp>
#include <pinocchio/algorithm/energy.hpp>
#include <pinocchio/algorithm/frames.hpp>
#include <pinocchio/algorithm/jacobian.hpp>
#include <pinocchio/algorithm/joint-configuration.hpp>
#include <pinocchio/algorithm/kinematics.hpp>
#include <pinocchio/algorithm/rnea.hpp>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <string>
#include <utility>
#include <vector>

namespace {

using pinocchio::Data;
using pinocchio::JointIndex;
using pinocchio::Model;
using pinocchio::SE3;
using Eigen::MatrixXd;
using Eigen::VectorXd;

enum Status : int {
  kOk = 0,
  kNotConverged = 1,  // Gauss-Newton stalled above the tolerance
  kSingular = 2,      // normal matrix A_depᵀ A_dep not positive definite
  kLimit = 3,         // a joint left its limits (index in the status payload)
  kPredictorRejected = 4,  // predictor step too long, or the solve jumped branch
};

struct Chain {
  Model model;
  Data data;
  int theta_q = 0;
  int theta_v = 0;
  bool theta_continuous = false;
  std::vector<int> dependent;       // velocity indices of the dependent joints
  std::vector<JointIndex> point_joint;  // loop frames a0, b0, a1, b1, ..., then contact
  std::vector<SE3> point_placement;
  int n_loops = 0;
  bool has_contact = false;
  std::vector<int> bounded_q;       // configuration indices with finite limits
  std::vector<double> lower, upper;
  std::vector<int> bounded_periodic;  // 1: revolute, wrapped modulo 2π into its limits
  double predictor_reach = 0.05;    // rad
  // last accepted solution (for the predictor)
  bool has_last = false;
  double last_theta = 0.0;
  VectorXd last_q, last_B, last_dB;
  // optional per-section wall-time accounting (bench/bench_twin.py, paper Fig. 6)
  bool profiling = false;
  double section_ns[6] = {0, 0, 0, 0, 0, 0};
  double profiled_calls = 0;
  // light evaluations (the compiled direct loop's stages, twin/direct_dp5.cpp): I_eff, Γ, G
  // from the spatial velocities and accelerations at q̇ = B, q̈ = dB/dθ (no CRBA / RNEA), and
  // only q, B, dB/dθ, the scalars, fingertip position and lever written
  bool light = false;
  // the tree, for the world-frame velocity pass (every joint has one velocity coordinate)
  std::vector<JointIndex> parent;  // per joint (0: the universe)
  std::vector<int> joint_v;        // per joint: its velocity index
  std::vector<std::vector<int>> point_support;  // per point: velocity indices of its support
  // work buffers (sized at load: an evaluation allocates nothing)
  Data::Matrix6x J6;
  MatrixXd A, normal;
  // A's dependent columns on its rows that are not identically zero (a planar linkage's
  // out-of-plane rows are exact zeros), row-major active × n_dep, and those rows
  std::vector<double> A_dep;
  std::vector<int> active_rows;
  int active = 0;
  VectorXd phi, q, q_try, start, step, B, dB, drift, rhs_dep;
  std::vector<Eigen::Vector3d> point_position;  // world positions of the loop points at q
  // world-frame spatial velocities v_i at q̇ = B, accelerations c_i at q̈ = 0, a_i at q̈ = dB/dθ
  std::vector<pinocchio::Motion> world_v, world_c, world_a;
  // whole evaluations (world_terms): world-frame composite inertias and bias forces of each
  // subtree, M, g(q), rnea(q, B, dB/dθ) − g(q)
  using Vector6 = Eigen::Matrix<double, 6, 1>;
  std::vector<pinocchio::Inertia> subtree_inertia;
  std::vector<pinocchio::Force> subtree_bias;
  MatrixXd mass;
  VectorXd gravity, bias;
  // gravity's potential energy [J] at potential_q (the last whole evaluation's pose)
  bool has_potential = false;
  double potential = 0.0;
  VectorXd potential_q;

  Chain(const Model& m) : model(m), data(m) {}
};

void with_theta(const Chain& c, VectorXd& q, double theta) {
  if (c.theta_continuous) {
    q[c.theta_q] = std::cos(theta);
    q[c.theta_q + 1] = std::sin(theta);
  } else {
    q[c.theta_q] = theta;
  }
}

// World position of point k at the kinematics in c.data.
Eigen::Vector3d point_world(const Chain& c, int k) {
  const SE3& oMi = c.data.oMi[c.point_joint[k]];
  return oMi.translation() + oMi.rotation() * c.point_placement[k].translation();
}

// Φ(q), A(q) and the largest loop gap; leaves data.oMi, data.J and the loop points' world
// positions at q. A's columns are the points' velocities per joint rate, v_j + ω_j × p from
// the world-frame joint Jacobian columns (what getFrameJacobian(LOCAL_WORLD_ALIGNED) returns).
double evaluate(Chain& c, const VectorXd& q) {
  pinocchio::computeJointJacobians(c.model, c.data, q);
  double residual = 0.0;
  c.A.setZero();
  for (int i = 0; i < c.n_loops; ++i) {
    Eigen::Vector3d gap = Eigen::Vector3d::Zero();
    for (int side = 0; side < 2; ++side) {
      const int k = 2 * i + side;
      const double sign = side == 0 ? 1.0 : -1.0;
      const Eigen::Vector3d p = point_world(c, k);
      c.point_position[k] = p;
      gap += sign * p;
      for (const int j : c.point_support[k]) {
        const auto column = c.data.J.col(j);
        c.A.block<3, 1>(3 * i, j) +=
            sign * (column.head<3>() + column.tail<3>().cross(p));
      }
    }
    c.phi.segment<3>(3 * i) = gap;
    residual = std::max(residual, gap.norm());
  }
  return residual;
}

// The world-frame spatial velocities v_i at q̇ = B and accelerations c_i at q̈ = 0 of every
// body, from the joint Jacobian columns S_j of data.J at q (no second kinematics pass):
// v_i = v_λ(i) + S_i B_i, c_i = c_λ(i) + v_i × S_i B_i (Ṡ_i = v_i × S_i in world axes).
void velocity_pass(Chain& c) {
  c.world_v[0].setZero();
  c.world_c[0].setZero();
  for (std::size_t i = 1; i < c.parent.size(); ++i) {
    const int j = c.joint_v[i];
    const pinocchio::Motion s(Eigen::Matrix<double, 6, 1>(c.data.J.col(j) * c.B[j]));
    c.world_v[i] = c.world_v[c.parent[i]] + s;
    c.world_c[i] = c.world_c[c.parent[i]] + c.world_v[i].cross(s);
  }
}

// Classical acceleration [m/s²] of point k at q̈ = 0 (as getFrameClassicalAcceleration in
// LOCAL_WORLD_ALIGNED): the spatial acceleration at p plus ω × ṗ.
Eigen::Vector3d point_drift(const Chain& c, int k) {
  const Eigen::Vector3d& p = c.point_position[k];
  const pinocchio::Motion& v = c.world_v[c.point_joint[k]];
  const pinocchio::Motion& a = c.world_c[c.point_joint[k]];
  const Eigen::Vector3d velocity = v.linear() + v.angular().cross(p);
  return a.linear() + a.angular().cross(p) + v.angular().cross(velocity);
}

// The rows of A (r × nv, element (k, v) at A[k·row_stride + v·column_stride]) that are not
// zero in every dependent column, into `rows`, and A's dependent columns on them into
// `out` (row-major active × n_dep); returns how many. Leaving out such rows changes no sum
// of the normal equations (they only add 0·x terms).
int gather_active(const double* A, int r, long row_stride, long column_stride,
                  const int* dependent, int n, int* rows, double* out) {
  int active = 0;
  for (int k = 0; k < r; ++k) {
    for (int j = 0; j < n; ++j) {
      if (A[k * row_stride + dependent[j] * column_stride] != 0.0) {
        rows[active++] = k;
        break;
      }
    }
  }
  for (int a = 0; a < active; ++a) {
    const double* row = A + rows[a] * row_stride;
    for (int j = 0; j < n; ++j) out[a * n + j] = row[dependent[j] * column_stride];
  }
  return active;
}

// λ = A_dep x on all r rows (zero on the rows gather_active left out) [N].
void active_product(const double* A_dep, const int* rows, int active, int n, const double* x,
                    int r, double* lambda) {
  std::fill(lambda, lambda + r, 0.0);
  for (int a = 0; a < active; ++a) {
    double sum = 0.0;
    for (int j = 0; j < n; ++j) sum += A_dep[a * n + j] * x[j];
    lambda[rows[a]] = sum;
  }
}

// c.A_dep and c.active_rows from c.A (column-major).
void gather_dependent(Chain& c) {
  const int r = static_cast<int>(c.A.rows()), n = static_cast<int>(c.dependent.size());
  c.active = gather_active(c.A.data(), r, 1, r, c.dependent.data(), n, c.active_rows.data(),
                           c.A_dep.data());
}

// The normal matrix N = AᵀA of a row-major r × n matrix A and its Cholesky factor L
// (N = L Lᵀ, the lower triangle of the row-major n × n L), written out for the small sizes of
// a linkage: N accumulated row by row (rank-one updates), the factor column by column.
// Eigen's dynamic-size product and LLT cost several times this arithmetic; the sizes up to
// kFixed are compiled with n known (loops unrolled), larger ones take the same code with n
// at run time. False when N is not positive definite (a pivot ≤ 0 or not a number: a
// singular pose).
constexpr int kFixed = 12;

template <int Fixed>
bool normal_cholesky_n(const double* A, int r, int n_runtime, double* L) {
  const int n = Fixed > 0 ? Fixed : n_runtime;
  constexpr int capacity = Fixed > 0 ? Fixed * Fixed : 1;
  double local[capacity];  // a fixed size accumulates in registers
  double* S = Fixed > 0 ? local : L;
#pragma GCC unroll 16
  for (int i = 0; i < n; ++i)
#pragma GCC unroll 16
    for (int j = 0; j <= i; ++j) S[i * n + j] = 0.0;
  for (int k = 0; k < r; ++k) {
    const double* row = A + k * n;
#pragma GCC unroll 16
    for (int i = 0; i < n; ++i) {
      const double a_i = row[i];
#pragma GCC unroll 16
      for (int j = 0; j <= i; ++j) S[i * n + j] += a_i * row[j];
    }
  }
#pragma GCC unroll 16
  for (int j = 0; j < n; ++j) {
    double pivot = S[j * n + j];
#pragma GCC unroll 16
    for (int k = 0; k < j; ++k) pivot -= S[j * n + k] * S[j * n + k];
    if (!(pivot > 0.0)) return false;
    pivot = std::sqrt(pivot);
    S[j * n + j] = pivot;
    const double inverse = 1.0 / pivot;
#pragma GCC unroll 16
    for (int i = j + 1; i < n; ++i) {
      double sum = S[i * n + j];
#pragma GCC unroll 16
      for (int k = 0; k < j; ++k) sum -= S[i * n + k] * S[j * n + k];
      S[i * n + j] = sum * inverse;
    }
  }
  if (Fixed > 0) {
#pragma GCC unroll 16
    for (int i = 0; i < n; ++i)
#pragma GCC unroll 16
      for (int j = 0; j <= i; ++j) L[i * n + j] = S[i * n + j];
  }
  return true;
}

// x ← N⁻¹ x (n) with the factor of normal_cholesky (forward then backward substitution).
template <int Fixed>
void cholesky_solve_n(const double* L, int n_runtime, double* x) {
  const int n = Fixed > 0 ? Fixed : n_runtime;
  constexpr int capacity = Fixed > 0 ? Fixed : 1;
  double local[capacity];
  double* y = Fixed > 0 ? local : x;
  if (Fixed > 0) {
#pragma GCC unroll 16
    for (int i = 0; i < n; ++i) y[i] = x[i];
  }
#pragma GCC unroll 16
  for (int i = 0; i < n; ++i) {
    double sum = y[i];
#pragma GCC unroll 16
    for (int k = 0; k < i; ++k) sum -= L[i * n + k] * y[k];
    y[i] = sum / L[i * n + i];
  }
#pragma GCC unroll 16
  for (int i = n - 1; i >= 0; --i) {
    double sum = y[i];
#pragma GCC unroll 16
    for (int k = i + 1; k < n; ++k) sum -= L[k * n + i] * y[k];
    y[i] = sum / L[i * n + i];
  }
  if (Fixed > 0) {
#pragma GCC unroll 16
    for (int i = 0; i < n; ++i) x[i] = y[i];
  }
}

template <int... Sizes>
bool normal_cholesky_dispatch(std::integer_sequence<int, Sizes...>, const double* A, int r,
                              int n, double* L) {
  bool done = false, ok = false;
  ((n == Sizes + 1 && !done ? (ok = normal_cholesky_n<Sizes + 1>(A, r, n, L), done = true)
                            : false),
   ...);
  return done ? ok : normal_cholesky_n<0>(A, r, n, L);
}

template <int... Sizes>
void cholesky_solve_dispatch(std::integer_sequence<int, Sizes...>, const double* L, int n,
                             double* x) {
  bool done = false;
  ((n == Sizes + 1 && !done ? (cholesky_solve_n<Sizes + 1>(L, n, x), done = true) : false),
   ...);
  if (!done) cholesky_solve_n<0>(L, n, x);
}

bool normal_cholesky(const double* A, int r, int n, double* L) {
  return normal_cholesky_dispatch(std::make_integer_sequence<int, kFixed>{}, A, r, n, L);
}

void cholesky_solve(const double* L, int n, double* x) {
  cholesky_solve_dispatch(std::make_integer_sequence<int, kFixed>{}, L, n, x);
}

// A_dep and the factor of its normal matrix (c.normal) at the pose of c.A.
bool factor(Chain& c) {
  gather_dependent(c);
  return normal_cholesky(c.A_dep.data(), c.active, static_cast<int>(c.dependent.size()),
                         c.normal.data());
}

// x_dep = argmin ‖A_dep x − rhs‖ (normal equations), scattered into a velocity vector.
template <typename Rhs>
void solve_dependent(Chain& c, const Eigen::MatrixBase<Rhs>& rhs, VectorXd& out) {
  const int n = static_cast<int>(c.dependent.size()), r = c.active;
  const double* A = c.A_dep.data();
  for (int j = 0; j < n; ++j) c.rhs_dep[j] = 0.0;
  for (int a = 0; a < r; ++a) {
    const double value = rhs[c.active_rows[a]];
    const double* row = A + a * n;
    for (int j = 0; j < n; ++j) c.rhs_dep[j] += row[j] * value;
  }
  cholesky_solve(c.normal.data(), n, c.rhs_dep.data());
  for (std::size_t j = 0; j < c.dependent.size(); ++j) out[c.dependent[j]] = c.rhs_dep[j];
}

// The rigid-body terms of a whole evaluation on the kinematics of evaluate() at q (data.oMi,
// the world-frame joint columns S_j in data.J) and velocity_pass() at q̇ = B (world_v,
// world_c), without another kinematics pass: with Y_i the world-frame spatial inertia of body
// i and Yc_i that of its subtree, M_kj = S_kᵀ Yc_j S_j for k on the support of j (CRBA),
// g_j = S_jᵀ Yc_j a_g with the base acceleration a_g = (−g, 0) (RNEA at rest), and the bias
// of q̇ = B, q̈ = dB/dθ: f_i = Y_i a_i + v_i ×* Y_i v_i summed over the subtree, projected on
// S_j (a_i = world_c_i + Σ_support S_k dB_k, Ṡ = v × S in world axes), plus the armature's
// share of M (its diagonal, and armature·dB/dθ in the bias, as Pinocchio's crba and rnea).
// Also gravity's potential energy −Σ m_i g·c_i [J] (as pinocchio::computePotentialEnergy).
void world_terms(Chain& c) {
  const Model& model = c.model;
  const Data& data = c.data;
  const int njoints = model.njoints;
  const Eigen::Vector3d g = model.gravity.linear();
  c.world_a[0].setZero();
  double potential = 0.0;
  for (int i = 1; i < njoints; ++i) {
    const int j = c.joint_v[i];
    c.world_a[i] = c.world_a[c.parent[i]] +
                   pinocchio::Motion(Eigen::Matrix<double, 6, 1>(data.J.col(j) * c.dB[j]));
    const pinocchio::Inertia Y = data.oMi[i].act(model.inertias[i]);
    potential -= Y.mass() * g.dot(Y.lever());
    const pinocchio::Motion& v = c.world_v[i];
    c.subtree_inertia[i] = Y;
    c.subtree_bias[i] = Y * (c.world_a[i] + c.world_c[i]) + v.cross(Y * v);
  }
  c.potential = potential;
  c.potential_q = c.q;
  c.has_potential = true;
  for (int i = njoints - 1; i > 1; --i) {  // Pinocchio orders a parent before its children
    const JointIndex p = c.parent[i];
    if (p == 0) continue;
    c.subtree_inertia[p] += c.subtree_inertia[i];
    c.subtree_bias[p] += c.subtree_bias[i];
  }
  for (int i = 1; i < njoints; ++i) {
    const int j = c.joint_v[i];
    const auto S = data.J.col(j);
    const pinocchio::Motion motion{Chain::Vector6(S)};
    c.bias[j] = S.dot(c.subtree_bias[i].toVector()) + model.armature[j] * c.dB[j];
    const pinocchio::Force force = c.subtree_inertia[i] * motion;
    // g_j = S_jᵀ Yc_j a_g = (Yc_j S_j)ᵀ a_g (Yc symmetric), a_g = (−g, 0)
    c.gravity[j] = -force.linear().dot(g);
    const Chain::Vector6 wrench = force.toVector();
    for (JointIndex k = static_cast<JointIndex>(i); k != 0; k = c.parent[k]) {
      const int m = c.joint_v[k];
      const double entry = data.J.col(m).dot(wrench);
      c.mass(m, j) = entry;
      c.mass(j, m) = entry;
    }
    c.mass(j, j) += model.armature[j];
  }
}

}  // namespace

extern "C" {

// Joint type codes (twin/native.py keeps the same table).
// 0-2 revolute X/Y/Z, 3 revolute about `axis`, 4-6 continuous X/Y/Z, 7 continuous about
// `axis`, 8-10 prismatic X/Y/Z, 11 prismatic along `axis`.
void* exo_chain_create(int n_joints, const int* types, const int* parents,
                       const double* placements,  // n_joints × 12: R (row-major 3×3), p
                       const double* axes,        // n_joints × 3
                       const double* inertias,    // n_joints × 13: m, c (3), I (row-major 3×3)
                       const double* gravity,     // 3
                       int theta_joint,           // Pinocchio joint id of the crank
                       int n_points, const int* point_joints,
                       const double* point_placements,  // n_points × 12
                       int n_loops, int has_contact, int n_bounded, const int* bounded_q,
                       const double* lower, const double* upper, double predictor_reach,
                       const int* bounded_periodic,  // n_bounded flags
                       const double* armature) {     // nv: rotor inertias on M's diagonal
  try {
    Model model;
    for (int j = 0; j < n_joints; ++j) {
      const double* pl = placements + 12 * j;
      Eigen::Matrix3d R;
      R << pl[0], pl[1], pl[2], pl[3], pl[4], pl[5], pl[6], pl[7], pl[8];
      const SE3 placement(R, Eigen::Vector3d(pl[9], pl[10], pl[11]));
      const Eigen::Vector3d axis(axes[3 * j], axes[3 * j + 1], axes[3 * j + 2]);
      pinocchio::JointModel joint;
      switch (types[j]) {
        case 0: joint = pinocchio::JointModelRX(); break;
        case 1: joint = pinocchio::JointModelRY(); break;
        case 2: joint = pinocchio::JointModelRZ(); break;
        case 3: joint = pinocchio::JointModelRevoluteUnaligned(axis); break;
        case 4: joint = pinocchio::JointModelRUBX(); break;
        case 5: joint = pinocchio::JointModelRUBY(); break;
        case 6: joint = pinocchio::JointModelRUBZ(); break;
        case 7: joint = pinocchio::JointModelRevoluteUnboundedUnaligned(axis); break;
        case 8: joint = pinocchio::JointModelPX(); break;
        case 9: joint = pinocchio::JointModelPY(); break;
        case 10: joint = pinocchio::JointModelPZ(); break;
        case 11: joint = pinocchio::JointModelPrismaticUnaligned(axis); break;
        default: return nullptr;
      }
      const JointIndex id =
          model.addJoint(static_cast<JointIndex>(parents[j]), joint, placement, "joint" + std::to_string(j + 1));
      const double* in = inertias + 13 * j;
      Eigen::Matrix3d I;
      I << in[4], in[5], in[6], in[7], in[8], in[9], in[10], in[11], in[12];
      model.appendBodyToJoint(id, pinocchio::Inertia(in[0], Eigen::Vector3d(in[1], in[2], in[3]), I),
                              SE3::Identity());
    }
    model.gravity.linear(Eigen::Vector3d(gravity[0], gravity[1], gravity[2]));
    model.armature = Eigen::Map<const VectorXd>(armature, model.nv);
    Chain* c = new Chain(model);
    const auto& crank = c->model.joints[theta_joint];
    c->theta_q = crank.idx_q();
    c->theta_v = crank.idx_v();
    c->theta_continuous = crank.nq() == 2;
    for (int v = 0; v < c->model.nv; ++v)
      if (v != c->theta_v) c->dependent.push_back(v);
    for (int k = 0; k < n_points; ++k) {
      const double* pl = point_placements + 12 * k;
      Eigen::Matrix3d R;
      R << pl[0], pl[1], pl[2], pl[3], pl[4], pl[5], pl[6], pl[7], pl[8];
      c->point_joint.push_back(static_cast<JointIndex>(point_joints[k]));
      c->point_placement.emplace_back(R, Eigen::Vector3d(pl[9], pl[10], pl[11]));
    }
    c->n_loops = n_loops;
    c->has_contact = has_contact != 0;
    c->bounded_q.assign(bounded_q, bounded_q + n_bounded);
    c->lower.assign(lower, lower + n_bounded);
    c->upper.assign(upper, upper + n_bounded);
    c->bounded_periodic.assign(bounded_periodic, bounded_periodic + n_bounded);
    c->predictor_reach = predictor_reach;
    const int nv = c->model.nv;
    const int rows = 3 * n_loops;
    c->J6 = Data::Matrix6x::Zero(6, nv);
    c->A = MatrixXd::Zero(rows, nv);
    c->A_dep.assign(static_cast<std::size_t>(rows) * (nv - 1), 0.0);
    c->active_rows.assign(rows, 0);
    c->phi = VectorXd::Zero(rows);
    c->drift = VectorXd::Zero(rows);
    c->step = VectorXd::Zero(nv);
    c->B = VectorXd::Zero(nv);
    c->dB = VectorXd::Zero(nv);
    c->q = VectorXd::Zero(c->model.nq);
    c->q_try = VectorXd::Zero(c->model.nq);
    c->start = VectorXd::Zero(c->model.nq);
    c->last_q = VectorXd::Zero(c->model.nq);
    c->last_B = VectorXd::Zero(nv);
    c->last_dB = VectorXd::Zero(nv);
    c->rhs_dep = VectorXd::Zero(nv - 1);
    c->normal = MatrixXd::Zero(nv - 1, nv - 1);
    const int njoints = c->model.njoints;
    c->parent.assign(njoints, 0);
    c->joint_v.assign(njoints, 0);
    for (int i = 1; i < njoints; ++i) {
      if (c->model.joints[i].nv() != 1) {
        delete c;
        return nullptr;
      }
      c->parent[i] = c->model.parents[i];
      c->joint_v[i] = c->model.joints[i].idx_v();
    }
    for (int k = 0; k < n_points; ++k) {
      std::vector<int> support;
      for (const JointIndex j : c->model.supports[c->point_joint[k]])
        if (j != 0) support.push_back(c->model.joints[j].idx_v());
      c->point_support.push_back(support);
    }
    c->point_position.assign(n_points, Eigen::Vector3d::Zero());
    c->world_v.assign(njoints, pinocchio::Motion::Zero());
    c->world_c.assign(njoints, pinocchio::Motion::Zero());
    c->world_a.assign(njoints, pinocchio::Motion::Zero());
    c->subtree_inertia.assign(njoints, pinocchio::Inertia::Zero());
    c->subtree_bias.assign(njoints, pinocchio::Force::Zero());
    c->mass = MatrixXd::Zero(nv, nv);
    c->gravity = VectorXd::Zero(nv);
    c->bias = VectorXd::Zero(nv);
    c->potential_q = VectorXd::Zero(c->model.nq);
    return c;
  } catch (...) {
    return nullptr;
  }
}

void exo_chain_destroy(void* handle) { delete static_cast<Chain*>(handle); }

void exo_chain_forget(void* handle) { static_cast<Chain*>(handle)->has_last = false; }

// Light evaluations on (1) or off (0): see Chain::light.
void exo_chain_light(void* handle, int on) { static_cast<Chain*>(handle)->light = on != 0; }

// Switch the per-section timing on or off; if `out` is given, copy the accumulated times
// [ns] of closure, B, fingertip, dB/dθ, rigid-body terms, output, then the number of
// timed calls (7 values), and reset them.
void exo_chain_profile(void* handle, int enable, double* out) {
  Chain& c = *static_cast<Chain*>(handle);
  c.profiling = enable != 0;
  if (out != nullptr) {
    for (int k = 0; k < 6; ++k) {
      out[k] = c.section_ns[k];
      c.section_ns[k] = 0.0;
    }
    out[6] = c.profiled_calls;
    c.profiled_calls = 0;
  }
}

// Close the chain at θ and evaluate every θ-only term.
//
// guess: a configuration (nq) to start from, or NULL to use the second-order predictor
//   q_last ⊕ (Δθ B + ½ Δθ² dB/dθ) from the last accepted solution.
// out (one buffer): q (nq) | B (nv) | dB/dθ (nv) | A (3·n_loops × nv, row-major) |
//   M (nv × nv, row-major) | residual [m], I_eff [kg·m²], Γ [kg·m²/rad], G [N·m] |
//   fingertip position (3) [m] | fingertip lever J_ce B (3) [m/rad] |
//   generalized gravity g(q) (nv) [N·m] | velocity bias rnea(q, B, dB/dθ) − g (nv) [N·m] |
//   fingertip Jacobian J_ce (3 × nv, row-major) [m/rad] |
//   status payload (3): residual [m], index of the bounded joint and its value on kLimit.
// Returns a Status code.
int exo_chain_terms(void* handle, double theta, const double* guess, double tolerance,
                    int max_iterations, double* out) {
  Chain& c = *static_cast<Chain*>(handle);
  const Model& model = c.model;
  Data& data = c.data;
  const int nq = model.nq, nv = model.nv, rows = 3 * c.n_loops;
  double* const payload = out + nq + 2 * nv + rows * nv + nv * nv + 4 + 6 + 5 * nv;
  const bool predicted = guess == nullptr;
  using Clock = std::chrono::steady_clock;
  Clock::time_point mark_time;
  if (c.profiling) mark_time = Clock::now();
  auto mark = [&](int section) {
    if (!c.profiling) return;
    const Clock::time_point now = Clock::now();
    c.section_ns[section] += std::chrono::duration<double, std::nano>(now - mark_time).count();
    mark_time = now;
  };
  VectorXd& start = c.start;
  if (predicted) {
    if (!c.has_last) return kPredictorRejected;
    const double dtheta = theta - c.last_theta;
    if (std::abs(dtheta) > c.predictor_reach) return kPredictorRejected;
    c.step = dtheta * (c.last_B + 0.5 * dtheta * c.last_dB);
    if (c.step.cwiseAbs().maxCoeff() > c.predictor_reach) return kPredictorRejected;
    pinocchio::integrate(model, c.last_q, c.step, start);
  } else {
    start = Eigen::Map<const VectorXd>(guess, nq);
  }
  c.q = start;
  with_theta(c, c.q, theta);
  double residual = evaluate(c, c.q);
  const double target = tolerance * 1e-2;
  bool singular = false;
  for (int iteration = 0; iteration < max_iterations && residual > target; ++iteration) {
    if (!factor(c)) { singular = true; break; }
    c.step.setZero();
    solve_dependent(c, -c.phi, c.step);
    double scale = 1.0, residual_try;
    // backtracking, as in Mechanism._newton
    while (true) {
      pinocchio::integrate(model, c.q, scale * c.step, c.q_try);
      residual_try = evaluate(c, c.q_try);
      if (residual_try < residual || scale < 1e-3) break;
      scale *= 0.5;
    }
    if (!(residual_try < residual)) {
      evaluate(c, c.q);  // leave A and the kinematics at the accepted q
      break;
    }
    c.q.swap(c.q_try);
    residual = residual_try;
  }
  payload[0] = residual;
  if (singular) return kSingular;
  if (!(residual <= tolerance)) return kNotConverged;
  // wandered far from the prediction (before any 2π wrap): maybe another branch
  const bool wandered = predicted && (c.q - start).cwiseAbs().maxCoeff() > c.predictor_reach;
  const double two_pi = 2.0 * M_PI;
  for (std::size_t k = 0; k < c.bounded_q.size(); ++k) {
    const double value = c.q[c.bounded_q[k]];
    const double lo = c.lower[k], hi = c.upper[k];
    if (lo - 1e-9 <= value && value <= hi + 1e-9) continue;
    if (c.bounded_periodic[k]) {  // as Mechanism._wrap_into_limits
      double shifted = value - two_pi * std::floor((value - lo) / two_pi);
      if (shifted > hi + 1e-9 && shifted - two_pi >= lo - 1e-9) shifted -= two_pi;
      if (lo - 1e-9 <= shifted && shifted <= hi + 1e-9) {
        c.q[c.bounded_q[k]] = shifted;
        continue;
      }
    }
    payload[1] = static_cast<double>(k);
    payload[2] = value;
    return kLimit;
  }
  if (wandered) return kPredictorRejected;
  mark(0);
  if (!factor(c)) return kSingular;
  // B: A B = 0 with B_θ = 1
  c.B.setZero();
  c.B[c.theta_v] = 1.0;
  solve_dependent(c, -c.A.col(c.theta_v), c.B);
  mark(1);
  // the bodies' world-frame velocities at q̇ = B and accelerations at q̈ = 0, from data.J
  velocity_pass(c);
  // fingertip, from the kinematics still at q; lever J_ce B = its velocity at q̇ = B
  Eigen::Vector3d tip = Eigen::Vector3d::Zero(), lever = Eigen::Vector3d::Zero();
  if (c.has_contact) {
    const int k = 2 * c.n_loops;
    tip = point_world(c, k);
    const pinocchio::Motion& v = c.world_v[c.point_joint[k]];
    lever = v.linear() + v.angular().cross(tip);
  }
  mark(2);
  // dB/dθ: A dB = −Ȧ(q, B) B, the loop frames' classical accelerations at q̈ = 0
  for (int i = 0; i < c.n_loops; ++i)
    c.drift.segment<3>(3 * i) = point_drift(c, 2 * i) - point_drift(c, 2 * i + 1);
  c.dB.setZero();
  solve_dependent(c, -c.drift, c.dB);
  mark(3);
  if (c.light) {
    // q̇ = B, q̈ = dB/dθ: I_eff = Σ vᵢᵀ Iᵢ vᵢ (+ armature), Γ = Bᵀ(M dB/dθ + C(q, B) B)
    // = Σ vᵢᵀ Iᵢ aᵢ (+ armature) since vᵢ · (vᵢ ×* Iᵢ vᵢ) = 0, G = Bᵀ g(q) = −Σ mᵢ g · ṗ_com,i
    // (world-frame v_i, a_i = c_i + Σ_support S_j dB_j moved into each body's frame)
    const Eigen::Vector3d g = model.gravity.linear();
    double inertia = 0.0, velocity_coefficient = 0.0, gravity_torque = 0.0;
    c.world_a[0].setZero();
    for (JointIndex i = 1; i < static_cast<JointIndex>(model.njoints); ++i) {
      const int j = c.joint_v[i];
      c.world_a[i] = c.world_a[c.parent[i]] +
                     pinocchio::Motion(Eigen::Matrix<double, 6, 1>(data.J.col(j) * c.dB[j]));
      const pinocchio::Inertia& body = model.inertias[i];
      const pinocchio::Motion v = data.oMi[i].actInv(c.world_v[i]);
      const pinocchio::Motion a = data.oMi[i].actInv(c.world_a[i] + c.world_c[i]);
      inertia += body.vtiv(v);
      velocity_coefficient += v.toVector().dot((body * a).toVector());
      const Eigen::Vector3d com_velocity =
          data.oMi[i].rotation() * (v.linear() + v.angular().cross(body.lever()));
      gravity_torque -= body.mass() * g.dot(com_velocity);
    }
    for (int j = 0; j < nv; ++j) {
      inertia += model.armature[j] * c.B[j] * c.B[j];
      velocity_coefficient += model.armature[j] * c.B[j] * c.dB[j];
    }
    mark(4);
    Eigen::Map<VectorXd>(out, nq) = c.q;
    Eigen::Map<VectorXd>(out + nq, nv) = c.B;
    Eigen::Map<VectorXd>(out + nq + nv, nv) = c.dB;
    double* o = out + nq + 2 * nv + rows * nv + nv * nv;
    o[0] = residual; o[1] = inertia; o[2] = velocity_coefficient; o[3] = gravity_torque;
    Eigen::Map<Eigen::Vector3d>{o + 4} = tip;
    Eigen::Map<Eigen::Vector3d>{o + 7} = lever;
    mark(5);
    if (c.profiling) c.profiled_calls += 1;
    c.has_last = true;
    c.last_theta = theta;
    c.last_q = c.q;
    c.last_B = c.B;
    c.last_dB = c.dB;
    return kOk;
  }
  // fingertip Jacobian J_ce (the whole buffer's last block), from data.J still at q
  c.J6.setZero();
  if (c.has_contact) {
    const int k = 2 * c.n_loops;
    pinocchio::getFrameJacobian(model, data, c.point_joint[k], c.point_placement[k],
                                pinocchio::LOCAL_WORLD_ALIGNED, c.J6);
  }
  // rigid-body terms: M (CRBA), g(q) and the velocity bias rnea(q, B, dB/dθ) − g(q), on the
  // kinematics already at q (world_terms)
  world_terms(c);
  const MatrixXd& mass = c.mass;
  const double inertia = c.B.dot(mass * c.B);
  const VectorXd& gravity = c.gravity;
  const double gravity_torque = c.B.dot(gravity);
  const double velocity_coefficient = c.B.dot(c.bias);
  mark(4);
  // out
  double* o = out;
  Eigen::Map<VectorXd>(o, nq) = c.q; o += nq;
  Eigen::Map<VectorXd>(o, nv) = c.B; o += nv;
  Eigen::Map<VectorXd>(o, nv) = c.dB; o += nv;
  Eigen::Map<Eigen::Matrix<double, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor>>(o, rows, nv) = c.A;
  o += rows * nv;
  Eigen::Map<Eigen::Matrix<double, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor>>(o, nv, nv) = mass;
  o += nv * nv;
  o[0] = residual; o[1] = inertia; o[2] = velocity_coefficient; o[3] = gravity_torque; o += 4;
  Eigen::Map<Eigen::Vector3d>{o} = tip;
  o += 3;
  Eigen::Map<Eigen::Vector3d>{o} = lever;
  o += 3;
  Eigen::Map<VectorXd>(o, nv) = gravity;
  o += nv;
  Eigen::Map<VectorXd>(o, nv) = c.bias;
  o += nv;
  Eigen::Map<Eigen::Matrix<double, 3, Eigen::Dynamic, Eigen::RowMajor>>(o, 3, nv) = c.J6.topRows<3>();
  mark(5);
  if (c.profiling) c.profiled_calls += 1;
  c.has_last = true;
  c.last_theta = theta;
  c.last_q = c.q;
  c.last_B = c.B;
  c.last_dB = c.dB;
  return kOk;
}

}  // extern "C"

extern "C" {

// Potential energy of gravity at q [J] (pinocchio::computePotentialEnergy, as the Python
// twin's energy balance), for the compiled direct loop (twin/direct_dp5.cpp).
double exo_chain_potential(void* handle, const double* q) {
  Chain& c = *static_cast<Chain*>(handle);
  const Eigen::Map<const VectorXd> config(q, c.model.nq);
  // a grid row's pose is the last whole evaluation's: its potential was computed there
  if (c.has_potential && config == c.potential_q) return c.potential;
  return pinocchio::computePotentialEnergy(c.model, c.data, config);
}

}  // extern "C"

extern "C" {

// After an exo_chain_terms call that returned kOk (its pose q, A_dep and the factor of
// N = A_depᵀ A_dep, data.oMi at q): the loop multipliers λ = A_dep N⁻¹ f_dep of a
// generalized force f (nv) [N·m] — the minimum-norm solution of Aᵀ λ = f for f in the range
// of Aᵀ, as Mechanism.loop_multipliers — and the world rotations of the points b0, b1, …
// and of the contact point (if any), for the live mirror's per-output evaluation
// (twin/dynamics.py, ReducedDynamics.outputs_continued).
// out: λ (3·n_loops) | R of each point b_i (9·n_loops, row-major 3×3) | R of the contact
//   point (9, when there is one).
void exo_chain_multipliers(void* handle, const double* f, double* out) {
  Chain& c = *static_cast<Chain*>(handle);
  const int rows = 3 * c.n_loops;
  const int n_dep = static_cast<int>(c.dependent.size());
  VectorXd f_dep(n_dep);
  for (int j = 0; j < n_dep; ++j) f_dep[j] = f[c.dependent[j]];
  cholesky_solve(c.normal.data(), n_dep, f_dep.data());
  active_product(c.A_dep.data(), c.active_rows.data(), c.active, n_dep, f_dep.data(), rows, out);
  using Rotation = Eigen::Matrix<double, 3, 3, Eigen::RowMajor>;
  double* o = out + rows;
  for (int i = 0; i < c.n_loops; ++i, o += 9) {
    const int k = 2 * i + 1;
    Eigen::Map<Rotation>{o} =
        c.data.oMi[c.point_joint[k]].rotation() * c.point_placement[k].rotation();
  }
  if (c.has_contact) {
    const int k = 2 * c.n_loops;
    Eigen::Map<Rotation>{o} =
        c.data.oMi[c.point_joint[k]].rotation() * c.point_placement[k].rotation();
  }
}

}  // extern "C"

extern "C" {

// Minimum-norm loop multipliers of n states at once (ReducedDynamics.loads_and_cuff_forces_
// stacked): for each state, λ = A_dep N⁻¹ f_dep with N = A_depᵀ A_dep, the solution of
// A_depᵀ λ = f_dep in the range of A_dep (as Mechanism.loop_multipliers).
// jacobian: n × rows × nv (row-major: A of each state); rhs: n × nv generalized forces
// [N·m]; dependent: n_dep velocity indices of the dependent joints; out: n × rows [N].
// Returns the number of states whose normal matrix was not positive definite (their rows
// of out are NaN).
long exo_least_norm_multipliers(long n, int rows, int nv, int n_dep, const int* dependent,
                                const double* jacobian, const double* rhs, double* out) {
  std::vector<double> A(static_cast<std::size_t>(rows) * n_dep), L(n_dep * n_dep), x(n_dep);
  std::vector<int> active_rows(rows);
  long failed = 0;
  for (long s = 0; s < n; ++s) {
    const double* J = jacobian + s * rows * nv;
    const double* f = rhs + s * nv;
    double* lambda = out + s * rows;
    // rows zero in every dependent column add nothing (as gather_dependent)
    const int active =
        gather_active(J, rows, nv, 1, dependent, n_dep, active_rows.data(), A.data());
    if (!normal_cholesky(A.data(), active, n_dep, L.data())) {
      for (int k = 0; k < rows; ++k) lambda[k] = NAN;
      failed += 1;
      continue;
    }
    for (int j = 0; j < n_dep; ++j) x[j] = f[dependent[j]];
    cholesky_solve(L.data(), n_dep, x.data());
    active_product(A.data(), active_rows.data(), active, n_dep, x.data(), rows, lambda);
  }
  return failed;
}

}  // extern "C"
