// The tangent pass of paramlearn_ros.core.sim.closed_loop.closed_loop_sensitivity in C++ (a
// CPython extension).
//
// run(spec) propagates d (q, qd) / d theta along one simulated closed loop and writes
// d q_T / d theta into spec["dq"] (n x d). Everything that does not depend on the tangent
// is computed by closed_loop_sensitivity for every step at once and passed in the dict
// ``spec`` (which documents the equations); per step k, with h the step:
//   du     = d_feedforward + kp (d_q_ref - dq) + kd (d_qd_ref - dqd)
//   dtau   = tau_q dq + (tau_v + diag(slope)) dqd + M du        (RNEA derivatives at u)
//   dtau[held] = 0                                                 (at the effort limit)
//   lag:   applied = a applied + (1 - a) tau,  d_applied = a d_applied + (1 - a) dtau
//   (I + (h + lead) M^-1 S) dqdd = qdd_q dq + (qdd_v - M^-1 R) dqd + M^-1 dtau
//                                  (ABA derivatives at torque - viscous - Coulomb)
//   dq += h dqd + h^2/2 dqdd,  dqd += h dqdd
// with S = diag(stiffness), R = diag(resisting) (column scalings, as numpy broadcasts them).
// The mass matrices of pinocchio::computeRNEADerivatives (data.M) and of
// computeABADerivatives (data.Minv) are made symmetric from their upper triangles, as the
// Python bindings return them. The Pinocchio calls are the instantiations of
// libpinocchio_default (the code pin.computeRNEADerivatives and pin.computeABADerivatives
// run), so the derivatives are the bindings' to the bit; the products and the LU solve are
// Eigen's, equal to numpy's to rounding (test/core/sim/test_tangent.py: 1e-10 relative).
//
// inertia_diagonals(spec) gives InertiaWeight (paramlearn_ros.core.model.problem) diag M(q)
// at each quadrature node (CRBA's diagonal, as pin.crba: the same library code on the same
// arguments, the same numbers to the bit) and, if spec["derivative"] is not None,
// d M_ii / d q_j. M_ii = S_i . (Ic_i S_i), S_i joint i's motion axis and Ic_i the inertia of
// the bodies it carries (its subtree), both in the world frame (CRBA's world convention:
// data.J, data.oYcrb). A joint j outside the subtree of i does not move S_i relative to Ic_i
// (j = i turns Ic_i about S_i); one inside it moves its own subtree at the spatial velocity
// S_j, d Ic_j / dq_j = S_j x* Ic_j - Ic_j S_j x, so that
//   d M_ii / d q_j = -2 (S_j x S_i) . (Ic_j S_i)   (j in the subtree of i, j != i), else 0.
// Every joint has one degree of freedom (revolute or prismatic).
//
// The GIL is released during the loops. The module is plain CPython; boost.python's
// converter registry (filled by ``import pinocchio``) gives the pinocchio::Model inside a
// pinocchio.Model.

#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include "_spec.hpp"

#include <pinocchio/multibody.hpp>
#include <pinocchio/algorithm/aba-derivatives.hpp>
#include <pinocchio/algorithm/crba.hpp>
#include <pinocchio/algorithm/frames.hpp>
#include <pinocchio/algorithm/jacobian.hpp>
#include <pinocchio/algorithm/rnea-derivatives.hpp>

#include <boost/python/converter/from_python.hpp>
#include <boost/python/converter/registered.hpp>

#include <Eigen/Eigenvalues>
#include <Eigen/LU>
#include <Eigen/QR>

#include <algorithm>
#include <cmath>
#include <limits>
#include <memory>
#include <stdexcept>
#include <string>
#include <vector>

using Vector = Eigen::VectorXd;
using Matrix = Eigen::MatrixXd;
using RowMajor = Eigen::Matrix<double, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor>;
using RowMap = Eigen::Map<const Vector>;
using SliceMap = Eigen::Map<const RowMajor>;
using In = Eigen::Ref<const Vector>;

namespace {

// A float64 array of the spec (Float64Buffer) with its rows and slices as Eigen maps.
class Array : public Float64Buffer {
 public:
  using Float64Buffer::Float64Buffer;
  // Row k of a matrix (steps, n) as a vector.
  RowMap row(Py_ssize_t k) const { return RowMap(data() + k * shape_[1], shape_[1]); }
  // Slice k of an array (steps, n, d) as an n x d matrix.
  SliceMap slice(Py_ssize_t k) const {
    return SliceMap(data() + k * shape_[1] * shape_[2], shape_[1], shape_[2]);
  }
};

const pinocchio::Model &model_of(PyObject *spec, const char *key, Py_ssize_t n) {
  void *model = boost::python::converter::get_lvalue_from_python(
      item(spec, key), boost::python::converter::registered<pinocchio::Model>::converters);
  if (!model) throw std::invalid_argument(std::string(key) + ": expected a pinocchio.Model");
  const pinocchio::Model &result = *static_cast<const pinocchio::Model *>(model);
  if (result.nq != n || result.nv != n)
    throw std::invalid_argument(std::string(key) + ": expected a model of n joints");
  return result;
}

// Pinocchio's derivative algorithms on Eigen::Ref arguments: the instantiations
// libpinocchio_default holds (extern templates), the very code of the Python bindings.
void rnea_derivatives(const pinocchio::Model &model, pinocchio::Data &data, const In &q,
                      const In &qd, const In &qdd) {
  pinocchio::computeRNEADerivatives(model, data, q, qd, qdd);
}

const Matrix &joint_inertia(const pinocchio::Model &model, pinocchio::Data &data, const In &q,
                            pinocchio::Convention convention) {
  return pinocchio::crba(model, data, q, convention);
}

void aba_derivatives(const pinocchio::Model &model, pinocchio::Data &data, const In &q,
                     const In &qd, const In &tau) {
  pinocchio::computeABADerivatives(model, data, q, qd, tau);
}

// The lower triangle of ``matrix`` from its upper one (the bindings' make_symmetric).
void symmetrize(Matrix &matrix) {
  matrix.triangularView<Eigen::StrictlyLower>() =
      matrix.transpose().triangularView<Eigen::StrictlyLower>();
}

// What the pass reads, from the spec dict (shapes: steps, n joints, d parameters).
struct Pass {
  Pass(PyObject *spec, Py_ssize_t steps, Py_ssize_t n, Py_ssize_t d)
      : h(spec, "h", {steps}),
        q(spec, "q", {steps, n}),
        qd(spec, "qd", {steps, n}),
        tau(spec, "tau", {steps, n}),
        u(spec, "u", {steps, n}),
        slope(spec, "slope", {steps, n}),
        held(spec, "held", {steps, n}),
        stiffness(spec, "stiffness", {steps, n}),
        viscous(spec, "viscous", {steps, n}),
        coulomb(spec, "coulomb", {steps, n}),
        resisting(spec, "resisting", {steps, n}),
        lead(spec, "lead", {n}),
        applied(spec, "applied", {n}),
        d_q_ref(spec, "d_q_ref", {steps, n, d}),
        d_qd_ref(spec, "d_qd_ref", {steps, n, d}),
        d_feedforward(spec, "d_feedforward", {steps, n, d}),
        dq(spec, "dq", {n, d}, true) {}
  Array h, q, qd, tau;
  Array u;          // the controller's acceleration input
  Array slope;      // d (the controller's friction) / d qd
  Array held;       // 1 where the torque is at its effort limit, else 0
  Array stiffness;  // the plant's Coulomb slope c s'(y) / v at the step's end
  Array viscous;    // the plant's viscous friction b qd
  Array coulomb;    // the plant's Coulomb friction c s(y) at the step's end
  Array resisting;  // viscous b + stiffness
  Array lead;       // the plant's Coulomb lead [s]
  Array applied;    // the lagging actuators' torque before the first step
  Array d_q_ref, d_qd_ref, d_feedforward;
  Array dq;  // out: d q_T / d theta
};

// The tangent loop (the GIL released); the matrices of a step are allocated once.
void propagate(const Pass &pass, const pinocchio::Model &controller,
               const pinocchio::Model &plant, const Array *decay, double kp, double kd,
               Py_ssize_t steps, Eigen::Index n, Eigen::Index d) {
  pinocchio::Data c_data(controller), p_data(plant);
  Matrix dq = Matrix::Zero(n, d), dqd = Matrix::Zero(n, d), d_applied = Matrix::Zero(n, d);
  Matrix du(n, d), dtau(n, d), rhs(n, d), dqdd(n, d);
  Matrix mass(n, n), tau_v(n, n), inverse_mass(n, n), qdd_v(n, n), system(n, n);
  Vector applied = RowMap(pass.applied.data(), n), force(n);
  Eigen::PartialPivLU<Matrix> lu(n);
  for (Py_ssize_t k = 0; k < steps; ++k) {
    const double h = pass.h[k];
    du = pass.d_feedforward.slice(k) + kp * (pass.d_q_ref.slice(k) - dq) +
         kd * (pass.d_qd_ref.slice(k) - dqd);
    rnea_derivatives(controller, c_data, pass.q.row(k), pass.qd.row(k), pass.u.row(k));
    mass = c_data.M;
    symmetrize(mass);
    tau_v = c_data.dtau_dv;
    tau_v.diagonal() += pass.slope.row(k);
    dtau.noalias() = c_data.dtau_dq.lazyProduct(dq);
    dtau.noalias() += tau_v.lazyProduct(dqd);
    dtau.noalias() += mass.lazyProduct(du);
    const RowMap held = pass.held.row(k);
    for (Eigen::Index j = 0; j < n; ++j)
      if (held[j] != 0.0) dtau.row(j).setZero();
    if (decay) {  // the actuators' first-order lag
      const double a = (*decay)[k];
      applied = a * applied + (1.0 - a) * pass.tau.row(k);
      d_applied = a * d_applied + (1.0 - a) * dtau;
      dtau = d_applied;
      force = applied - pass.viscous.row(k) - pass.coulomb.row(k);
    } else {
      force = pass.tau.row(k) - pass.viscous.row(k) - pass.coulomb.row(k);
    }
    aba_derivatives(plant, p_data, pass.q.row(k), pass.qd.row(k), force);
    inverse_mass = p_data.Minv;
    symmetrize(inverse_mass);
    const RowMap stiffness = pass.stiffness.row(k), resisting = pass.resisting.row(k);
    qdd_v = p_data.ddq_dv;
    for (Eigen::Index j = 0; j < n; ++j) {
      const double gain = h + pass.lead[j];
      for (Eigen::Index i = 0; i < n; ++i) {
        system(i, j) = (i == j ? 1.0 : 0.0) + gain * inverse_mass(i, j) * stiffness[j];
        qdd_v(i, j) -= inverse_mass(i, j) * resisting[j];
      }
    }
    rhs.noalias() = p_data.ddq_dq.lazyProduct(dq);
    rhs.noalias() += qdd_v.lazyProduct(dqd);
    rhs.noalias() += inverse_mass.lazyProduct(dtau);
    lu.compute(system);
    dqdd = lu.solve(rhs);
    dq = dq + h * dqd + (0.5 * h * h) * dqdd;
    dqd = dqd + h * dqdd;
  }
  Eigen::Map<RowMajor>(pass.dq.data(), n, d) = dq;
}

// ``body()`` with the GIL released; its C++ exception becomes a RuntimeError.
template <typename Body>
void without_gil(Body body) {
  std::string error;
  Py_BEGIN_ALLOW_THREADS
  try {
    body();
  } catch (const std::exception &exception) {
    error = exception.what();
  }
  Py_END_ALLOW_THREADS
  if (!error.empty()) {
    PyErr_SetString(PyExc_RuntimeError, error.c_str());
    throw PythonError();
  }
}

// One tangent pass (see the top of the file); spec["dq"] is filled in.
void run(PyObject *spec) {
  if (!PyDict_Check(spec)) throw std::invalid_argument("spec must be a dict");
  const Py_ssize_t steps = integer(spec, "steps"), n = integer(spec, "n"),
                   d = integer(spec, "d");
  if (steps < 1 || n < 1 || d < 1) throw std::invalid_argument("steps, n and d must be >= 1");
  const Pass pass(spec, steps, n, d);
  const pinocchio::Model &controller = model_of(spec, "controller", n);
  const pinocchio::Model &plant = model_of(spec, "plant", n);
  const double kp = number(spec, "kp"), kd = number(spec, "kd");
  std::unique_ptr<Array> decay;
  if (item(spec, "decay") != Py_None) decay.reset(new Array(spec, "decay", {steps}));
  without_gil([&] { propagate(pass, controller, plant, decay.get(), kp, kd, steps, n, d); });
}

// The inertia diagonals and their derivatives at the nodes (see the top of the file).
void diagonals(PyObject *spec) {
  if (!PyDict_Check(spec)) throw std::invalid_argument("spec must be a dict");
  const Py_ssize_t nodes = integer(spec, "nodes"), n = integer(spec, "n");
  if (nodes < 1 || n < 1) throw std::invalid_argument("nodes and n must be >= 1");
  const pinocchio::Model &model = model_of(spec, "model", n);
  for (pinocchio::JointIndex i = 1; i < static_cast<pinocchio::JointIndex>(model.njoints); ++i)
    if (model.nvs[i] != 1 || model.nqs[i] != 1)
      throw std::invalid_argument("model: expected joints of one degree of freedom");
  const Array q(spec, "q", {nodes, n}), diagonal(spec, "diagonal", {nodes, n}, true);
  std::unique_ptr<Array> derivative;
  if (item(spec, "derivative") != Py_None)
    derivative.reset(new Array(spec, "derivative", {nodes, n, n}, true));
  without_gil([&] {
    pinocchio::Data data(model), world(model);
    for (Py_ssize_t k = 0; k < nodes; ++k) {
      Eigen::Map<Vector>(diagonal.data() + k * n, n) =
          joint_inertia(model, data, q.row(k), pinocchio::Convention::LOCAL).diagonal();
      if (!derivative) continue;
      Eigen::Map<RowMajor> rows(derivative->data() + k * n * n, n, n);
      rows.setZero();
      joint_inertia(model, world, q.row(k), pinocchio::Convention::WORLD);
      for (pinocchio::JointIndex i = 1; i < static_cast<pinocchio::JointIndex>(model.njoints);
           ++i) {
        const int vi = model.idx_vs[i];
        const pinocchio::Motion axis(world.J.col(vi));
        for (const pinocchio::JointIndex j : model.subtrees[i]) {
          if (j == i) continue;
          const int vj = model.idx_vs[j];
          const pinocchio::Motion other(world.J.col(vj));
          rows(vi, vj) = -2.0 * other.cross(axis).dot(world.oYcrb[j] * axis);
        }
      }
    }
  });
}

// ---------------------------------------------------------------- the reduced problem
// reduced_newton(spec): ReducedProblem._newton (paramlearn_ros.core.learning.planning) from
// one start: min 1/2 (q - c)^T W (q - c) s.t. h(q) = goal, lower <= q <= upper, by Newton's
// method on the constraint manifold (the docstring there says how); h is the tip frame's
// position along the task rows, its Jacobian J_k = v_k + w_k x p and Hessian w_a x J_b (a
// the joint nearer the base) from the world-frame joint axes (v, w) of the joints carrying
// the tip (RobotModel.task_derivatives). Writes spec["q"] (the solution, or the last
// iterate) and returns through spec["result"] (a float64 array of 2): [steps, converged].
struct Reduced {
  const pinocchio::Model &model;
  mutable pinocchio::Data data;
  pinocchio::FrameIndex frame;
  std::vector<int> rows;
  Vector support;  // 1 for the columns of the joints carrying the tip
  Matrix W;
  Vector c, goal, lower, upper;
  int n, m;
  // the constants of planning.py (NEWTON_* and the rest)
  int iterations, restore_iterations, start_iterations;
  double feasibility, step_tolerance, start_step, curvature, smallest_step;

  Reduced(const pinocchio::Model &model_, PyObject *spec, int n_, int m_)
      : model(model_), data(model_), n(n_), m(m_) {
    frame = static_cast<pinocchio::FrameIndex>(integer(spec, "frame"));
    if (frame >= model.frames.size()) throw std::invalid_argument("frame: not in the model");
    const Array task_rows(spec, "rows", {m});
    for (int i = 0; i < m; ++i) rows.push_back(static_cast<int>(task_rows[i]));
    for (const int row : rows)
      if (row < 0 || row > 2) throw std::invalid_argument("rows: expected 0, 1 or 2");
    support = Vector::Zero(n);
    for (const pinocchio::JointIndex joint : model.supports[model.frames[frame].parentJoint])
      if (joint > 0) support[model.idx_vs[joint]] = 1.0;
    const Array weight(spec, "W", {n, n}), offset(spec, "c", {n}), target(spec, "goal", {m}),
        low(spec, "lower", {n}), high(spec, "upper", {n});
    W = Eigen::Map<const RowMajor>(weight.data(), n, n);
    c = Eigen::Map<const Vector>(offset.data(), n);
    goal = Eigen::Map<const Vector>(target.data(), m);
    lower = Eigen::Map<const Vector>(low.data(), n);
    upper = Eigen::Map<const Vector>(high.data(), n);
    iterations = integer(spec, "iterations");
    restore_iterations = integer(spec, "restore_iterations");
    start_iterations = integer(spec, "start_iterations");
    feasibility = number(spec, "feasibility");
    step_tolerance = number(spec, "step");
    start_step = number(spec, "start_step");
    curvature = number(spec, "curvature");
    smallest_step = number(spec, "smallest_step");
  }

  double cost(const Vector &q) const { return 0.5 * (q - c).dot(W * (q - c)); }

  // h(q) - goal, J, and the Hessians d2h_i/dq2 (m of n x n).
  void kinematics(const Vector &q, Vector &miss, Matrix &J, std::vector<Matrix> &H) const {
    pinocchio::computeJointJacobians(model, data, q);
    pinocchio::updateFramePlacement(model, data, frame);
    const Eigen::Vector3d p = data.oMf[frame].translation();
    Eigen::Matrix<double, 3, Eigen::Dynamic> w(3, n), full(3, n);
    for (int j = 0; j < n; ++j) {
      const Eigen::Vector3d v = data.J.col(j).head<3>() * support[j];
      w.col(j) = data.J.col(j).tail<3>() * support[j];
      full.col(j) = v + w.col(j).cross(p);
    }
    miss.resize(m);
    J.resize(m, n);
    H.assign(m, Matrix(n, n));
    for (int i = 0; i < m; ++i) {
      miss[i] = p[rows[i]] - goal[i];
      J.row(i) = full.row(rows[i]);
    }
    for (int j = 0; j < n; ++j)
      for (int k = j; k < n; ++k) {
        const Eigen::Vector3d crossed = w.col(j).cross(full.col(k));
        for (int i = 0; i < m; ++i) H[i](j, k) = H[i](k, j) = crossed[rows[i]];
      }
  }

  static std::vector<int> indices(const std::vector<bool> &held, bool value) {
    std::vector<int> result;
    for (std::size_t j = 0; j < held.size(); ++j)
      if (held[j] == value) result.push_back(static_cast<int>(j));
    return result;
  }

  static Matrix columns(const Matrix &A, const std::vector<int> &cols) {
    Matrix result(A.rows(), cols.size());
    for (std::size_t j = 0; j < cols.size(); ++j) result.col(j) = A.col(cols[j]);
    return result;
  }

  // One step of least norm towards h(q) = goal from a start (ReducedProblem._start_step);
  // false where the joints off their limits cannot take it.
  bool start_step_(Vector &q, const Matrix &J, const Vector &miss) const {
    std::vector<bool> free(n, true);
    while (static_cast<int>(std::count(free.begin(), free.end(), true)) >= m) {
      const std::vector<int> cols = indices(free, true);
      const Matrix Jf = columns(J, cols);
      const Vector solved = Jf.transpose() * (Jf * Jf.transpose()).partialPivLu().solve(miss);
      Vector step = Vector::Zero(n);
      for (std::size_t j = 0; j < cols.size(); ++j) step[cols[j]] = -solved[j];
      if (!step.allFinite()) return false;
      bool out = false;
      for (int j = 0; j < n; ++j)
        if (free[j] && ((q[j] <= lower[j] && step[j] < 0) || (q[j] >= upper[j] && step[j] > 0))) {
          free[j] = false;
          out = true;
        }
      if (!out) {
        step *= start_step / std::max(start_step, step.cwiseAbs().maxCoeff());
        q = (q + step).cwiseMax(lower).cwiseMin(upper);
        return true;
      }
    }
    return false;
  }

  // ReducedProblem._restore: q onto h(q) = goal in the joints not held; false where that
  // leaves the limits or does not converge.
  bool restore(Vector &q, const std::vector<bool> &held, bool start, Matrix &J,
               std::vector<Matrix> &H) const {
    const std::vector<int> cols = indices(held, false);
    Vector miss;
    for (int count = 0; count < (start ? start_iterations : restore_iterations); ++count) {
      kinematics(q, miss, J, H);
      if (miss.cwiseAbs().maxCoeff() < feasibility) return true;
      if (start) {
        if (!start_step_(q, J, miss)) return false;
        continue;
      }
      if (static_cast<int>(cols.size()) < m) return false;
      const Matrix Jf = columns(J, cols);
      const Vector step = Jf.transpose() * (Jf * Jf.transpose()).partialPivLu().solve(miss);
      if (!step.allFinite()) return false;
      for (std::size_t j = 0; j < cols.size(); ++j) q[cols[j]] -= step[j];
      for (int j = 0; j < n; ++j)
        if (q[j] < lower[j] || q[j] > upper[j]) return false;
    }
    return false;
  }

  // The solve from q (ReducedProblem._newton): (steps, converged); q the solution.
  std::pair<int, bool> solve(Vector &q) const {
    std::vector<bool> held(n, false);
    Matrix J;
    std::vector<Matrix> H;
    q = q.cwiseMax(lower).cwiseMin(upper);
    if (!restore(q, held, true, J, H)) return {0, false};
    const double floor = curvature * W.diagonal().cwiseAbs().maxCoeff();
    for (int iteration = 1; iteration <= iterations; ++iteration) {
      const Vector gradient = W * (q - c);
      const std::vector<int> cols = indices(held, false);
      const int k = static_cast<int>(cols.size());
      if (k <= m) return {iteration, false};
      const Matrix Jf = columns(J, cols);
      Vector gf(k);
      for (int j = 0; j < k; ++j) gf[j] = gradient[cols[j]];
      const Vector lam = -(Jf * Jf.transpose()).partialPivLu().solve(Jf * gf);
      Matrix lagrangian = W;
      for (int i = 0; i < m; ++i) lagrangian += lam[i] * H[i];
      Matrix Hf(k, k);
      for (int a = 0; a < k; ++a)
        for (int b = 0; b < k; ++b) Hf(a, b) = lagrangian(cols[a], cols[b]);
      const Eigen::HouseholderQR<Matrix> qr(Jf.transpose());
      const Matrix Q = qr.householderQ();
      const Matrix basis = Q.rightCols(k - m);
      const Matrix reduced = basis.transpose() * Hf * basis;
      const double lowest = Eigen::SelfAdjointEigenSolver<Matrix>(
          reduced, Eigen::EigenvaluesOnly).eigenvalues()[0];
      const double shift = lowest <= 0.0 ? std::max(0.0, floor - lowest) : 0.0;
      const Matrix shifted = reduced + shift * Matrix::Identity(k - m, k - m);
      const Vector tangent = -basis * shifted.partialPivLu().solve(basis.transpose() * gf);
      if (!tangent.allFinite() || !lam.allFinite()) return {iteration, false};
      Vector step = Vector::Zero(n);
      for (int j = 0; j < k; ++j) step[cols[j]] = tangent[j];
      if (shift == 0.0 && step.cwiseAbs().maxCoeff() < step_tolerance) {
        const Vector pull = gradient + J.transpose() * lam;
        int off = -1;
        for (int j = 0; j < n; ++j)
          if (held[j] && (q[j] <= lower[j] ? pull[j] < 0.0 : pull[j] > 0.0) &&
              (off < 0 || std::abs(pull[j]) > std::abs(pull[off])))
            off = j;
        if (off < 0) return {iteration, true};
        held[off] = false;
        continue;
      }
      int blocking = 0;
      double longest = std::numeric_limits<double>::infinity();
      for (int j = 0; j < n; ++j) {
        if (step[j] == 0.0) continue;
        const double ratio = ((step[j] < 0 ? lower[j] : upper[j]) - q[j]) / step[j];
        if (ratio < longest) {
          longest = ratio;
          blocking = j;
        }
      }
      longest = std::min(1.0, longest);
      if (longest <= 0.0) {
        held[blocking] = true;
        continue;
      }
      const double here = cost(q), slope = gradient.dot(step);
      double alpha = longest;
      bool accepted = false;
      std::vector<bool> hold;
      Vector trial;
      Matrix trial_J;
      std::vector<Matrix> trial_H;
      while (alpha > smallest_step) {
        trial = q + alpha * step;
        hold = held;
        if (alpha == longest && longest < 1.0) {
          trial[blocking] = step[blocking] < 0 ? lower[blocking] : upper[blocking];
          hold[blocking] = true;
        }
        if (restore(trial, hold, false, trial_J, trial_H) &&
            cost(trial) <= here + 1e-4 * alpha * slope) {
          accepted = true;
          break;
        }
        alpha *= 0.5;
      }
      if (!accepted) return {iteration, false};
      q = trial;
      J = trial_J;
      H = trial_H;
      held = hold;
    }
    return {iterations, false};
  }
};

void reduced_newton(PyObject *spec) {
  if (!PyDict_Check(spec)) throw std::invalid_argument("spec must be a dict");
  const Py_ssize_t n = integer(spec, "n"), m = integer(spec, "m");
  if (n < 1 || m < 1 || m > 3) throw std::invalid_argument("n >= 1 and 1 <= m <= 3");
  const pinocchio::Model &model = model_of(spec, "model", n);
  for (pinocchio::JointIndex i = 1; i < static_cast<pinocchio::JointIndex>(model.njoints); ++i)
    if (model.nvs[i] != 1 || model.nqs[i] != 1)
      throw std::invalid_argument("model: expected joints of one degree of freedom");
  const Reduced problem(model, spec, static_cast<int>(n), static_cast<int>(m));
  const Array q_array(spec, "q", {n}, true), result(spec, "result", {2}, true);
  Eigen::Map<Vector> q_out(q_array.data(), n);
  Vector q = q_out;
  std::pair<int, bool> outcome;
  without_gil([&] { outcome = problem.solve(q); });
  q_out = q;
  result.data()[0] = outcome.first;
  result.data()[1] = outcome.second ? 1.0 : 0.0;
}

PyObject *reduced_pass(PyObject *, PyObject *spec) { return guarded(reduced_newton, spec); }

// ------------------------------------------------------------------ the cold start
// feedback_run(spec): the loop of cold_start.feedback_theta (paramlearn_ros.core.learning):
// a resolved-acceleration controller on qdd = u tracking spec["reference"] (steps x 3 x m:
// the task position, velocity and acceleration of each step), from spec["q0"], spec["qd0"];
// per step, with J the tip frame's Jacobian (LOCAL_WORLD_ALIGNED, the task rows) and J+
// its pseudoinverse (Eigen's complete orthogonal decomposition: numpy's pinv to rounding),
//   command = a_ref + damping (v_ref - J qd) + gain (p_ref - h(q)) - (J(q + eps qd) - J) qd / eps
//   u = J+ command - null_damping (I - J+ J) qd,  q += dt qd + dt^2/2 u,  qd += dt u
// into spec["u"] (steps x n).
void feedback_run(PyObject *spec) {
  if (!PyDict_Check(spec)) throw std::invalid_argument("spec must be a dict");
  const Py_ssize_t steps = integer(spec, "steps"), n = integer(spec, "n"),
                   m = integer(spec, "m");
  if (steps < 1 || n < 1 || m < 1 || m > 3)
    throw std::invalid_argument("steps, n >= 1 and 1 <= m <= 3");
  const pinocchio::Model &model = model_of(spec, "model", n);
  const auto frame = static_cast<pinocchio::FrameIndex>(integer(spec, "frame"));
  if (frame >= model.frames.size()) throw std::invalid_argument("frame: not in the model");
  const Array task_rows(spec, "rows", {m}), q0(spec, "q0", {n}), qd0(spec, "qd0", {n}),
      reference(spec, "reference", {steps, 3, m}), u_log(spec, "u", {steps, n}, true);
  std::vector<int> rows;
  for (Py_ssize_t i = 0; i < m; ++i) {
    rows.push_back(static_cast<int>(task_rows[i]));
    if (rows.back() < 0 || rows.back() > 2) throw std::invalid_argument("rows: 0, 1 or 2");
  }
  const double gain = number(spec, "gain"), damping = number(spec, "damping"),
               null_damping = number(spec, "null_damping"), dt = number(spec, "dt"),
               eps = number(spec, "eps");
  without_gil([&] {
    pinocchio::Data data(model);
    Matrix frame_jacobian = Matrix::Zero(6, n);
    auto jacobian = [&](const Vector &q) {
      frame_jacobian.setZero();
      pinocchio::computeFrameJacobian(model, data, q, frame, pinocchio::LOCAL_WORLD_ALIGNED,
                                      frame_jacobian);
      Matrix J(m, n);
      for (Py_ssize_t i = 0; i < m; ++i) J.row(i) = frame_jacobian.row(rows[i]);
      return J;
    };
    Vector q = Eigen::Map<const Vector>(q0.data(), n),
           qd = Eigen::Map<const Vector>(qd0.data(), n), tip(m);
    const Matrix identity = Matrix::Identity(n, n);
    for (Py_ssize_t k = 0; k < steps; ++k) {
      const SliceMap ref = reference.slice(k);  // rows p, v, a
      const Matrix J = jacobian(q);
      const Vector jdot_qd = (jacobian(q + eps * qd) - J) * qd / eps;
      pinocchio::framesForwardKinematics(model, data, q);
      for (Py_ssize_t i = 0; i < m; ++i) tip[i] = data.oMf[frame].translation()[rows[i]];
      const Vector command = ref.row(2).transpose() +
                             damping * (ref.row(1).transpose() - J * qd) +
                             gain * (ref.row(0).transpose() - tip) - jdot_qd;
      const Matrix pinv = J.completeOrthogonalDecomposition().pseudoInverse();
      const Vector u = pinv * command - null_damping * (identity - pinv * J) * qd;
      Eigen::Map<Vector>(u_log.data() + k * n, n) = u;
      q = q + dt * qd + 0.5 * dt * dt * u;
      qd = qd + dt * u;
    }
  });
}

PyObject *feedback_pass(PyObject *, PyObject *spec) { return guarded(feedback_run, spec); }

PyObject *run_pass(PyObject *, PyObject *spec) { return guarded(run, spec); }

PyObject *inertia_pass(PyObject *, PyObject *spec) { return guarded(diagonals, spec); }

PyMethodDef methods[] = {
    {"run", run_pass, METH_O,
     "run(spec): the tangent pass along one closed loop; d q_T / d theta into spec['dq'] "
     "(see closed_loop.closed_loop_sensitivity)."},
    {"inertia_diagonals", inertia_pass, METH_O,
     "inertia_diagonals(spec): diag M(q) at each node into spec['diagonal'] and, unless "
     "spec['derivative'] is None, d M_ii / d q_j into it (see problem.InertiaWeight)."},
    {"reduced_newton", reduced_pass, METH_O,
     "reduced_newton(spec): the reduced problem's Newton solve from spec['q'] into it; "
     "spec['result'] = [steps, converged] (see planning.ReducedProblem._newton)."},
    {"feedback_run", feedback_pass, METH_O,
     "feedback_run(spec): the feedback controller's u(t) of the cold start into spec['u'] "
     "(see cold_start.feedback_theta)."},
    {nullptr, nullptr, 0, nullptr}};

PyModuleDef module = {PyModuleDef_HEAD_INIT, "_tangent",
                      "The closed loop's tangent pass (paramlearn_ros.core.sim.closed_loop).",
                      -1, methods, nullptr, nullptr, nullptr, nullptr};

}  // namespace

PyMODINIT_FUNC PyInit__tangent() { return PyModule_Create(&module); }
