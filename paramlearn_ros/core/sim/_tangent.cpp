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
#include <pinocchio/algorithm/rnea-derivatives.hpp>

#include <boost/python/converter/from_python.hpp>
#include <boost/python/converter/registered.hpp>

#include <Eigen/LU>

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

long integer(PyObject *spec, const char *key) {
  const long result = PyLong_AsLong(item(spec, key));
  if (result == -1 && PyErr_Occurred()) throw PythonError();
  return result;
}

// A C-contiguous float64 array (numpy) of a given shape, held for the call.
class Array {
 public:
  Array(PyObject *spec, const char *key, std::vector<Py_ssize_t> shape, bool writable = false)
      : shape_(shape) {
    const int flags = PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | (writable ? PyBUF_WRITABLE : 0);
    if (PyObject_GetBuffer(item(spec, key), &view_, flags) != 0) throw PythonError();
    bool shaped = view_.ndim == static_cast<int>(shape.size());
    for (std::size_t axis = 0; shaped && axis < shape.size(); ++axis)
      shaped = view_.shape[axis] == shape[axis];
    if (std::string(view_.format) != "d" || !shaped) {
      PyBuffer_Release(&view_);
      std::string expected;
      for (const Py_ssize_t size : shape)
        expected += (expected.empty() ? "" : ", ") + std::to_string(size);
      throw std::invalid_argument(std::string(key) + ": expected a float64 array of shape (" +
                                  expected + ")");
    }
  }
  ~Array() { PyBuffer_Release(&view_); }
  Array(const Array &) = delete;
  Array &operator=(const Array &) = delete;

  double *data() const { return static_cast<double *>(view_.buf); }
  double operator[](Py_ssize_t k) const { return data()[k]; }
  // Row k of a matrix (steps, n) as a vector.
  RowMap row(Py_ssize_t k) const { return RowMap(data() + k * shape_[1], shape_[1]); }
  // Slice k of an array (steps, n, d) as an n x d matrix.
  SliceMap slice(Py_ssize_t k) const {
    return SliceMap(data() + k * shape_[1] * shape_[2], shape_[1], shape_[2]);
  }

 private:
  Py_buffer view_;
  std::vector<Py_ssize_t> shape_;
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

PyObject *run_pass(PyObject *, PyObject *spec) { return guarded(run, spec); }

PyObject *inertia_pass(PyObject *, PyObject *spec) { return guarded(diagonals, spec); }

PyMethodDef methods[] = {
    {"run", run_pass, METH_O,
     "run(spec): the tangent pass along one closed loop; d q_T / d theta into spec['dq'] "
     "(see closed_loop.closed_loop_sensitivity)."},
    {"inertia_diagonals", inertia_pass, METH_O,
     "inertia_diagonals(spec): diag M(q) at each node into spec['diagonal'] and, unless "
     "spec['derivative'] is None, d M_ii / d q_j into it (see problem.InertiaWeight)."},
    {nullptr, nullptr, 0, nullptr}};

PyModuleDef module = {PyModuleDef_HEAD_INIT, "_tangent",
                      "The closed loop's tangent pass (paramlearn_ros.core.sim.closed_loop).",
                      -1, methods, nullptr, nullptr, nullptr, nullptr};

}  // namespace

PyMODINIT_FUNC PyInit__tangent() { return PyModule_Create(&module); }
