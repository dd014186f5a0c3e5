// The MAP minimisation of paramlearn_ros.core.identification.posterior.maximum in C++ (a
// CPython extension): the negative log posterior of one torque regression, its gradient and
// Gauss-Newton-plus-prior Hessian, the physical bodies' reach, and the damped bounded Newton
// method that minimises it (test/core/identification/reference_posterior.py writes out the
// same in numpy, which test_posterior.py compares with this to rounding).
//
// maximum(spec) minimises, over u = x[columns] (x = spec["x_start"] elsewhere),
//   F(u) = data(x) + sum_i weight_i (u_(ends+i) - centre_i)^2 / 2
//          + [bodies] |theta(u[:10 B])|^2 / (2 s^2)
// with, per joint j of the normal equations (normal_j, moment_j, energy_j),
//   var_j = max((normal_j x - 2 moment_j) . x + energy_j, 0) / samples + floor_j,
//   data  = independent / 2 sum_j log var_j          (spec["weights"] None: profiled)
//         = samples / 2 sum_j w_j (var_j - floor_j)  (fixed weights w_j)
// theta the bodies' log-Cholesky coordinates relative to the nominal factors L0 (J = L0 E
// E^T L0^T, E lower triangular with diagonal exp(theta[:4]) and strict lower part theta[4:],
// in numpy's tril_indices(4, -1) order; infinite F where a body is not physical). Gradient
// sum_j g_j (normal_j x - moment_j)[columns] with g_j = independent / (samples var_j) (or
// w_j), Hessian sum_j g_j normal_j[columns, columns], plus the tail prior's and the bodies'
// exact prior terms (the reference's _body_prior: B^-T theta and B^-T (1 - sum_k g_k d^2
// x_k / d theta^2) B^-1, B = dx / d theta). The minimisation is that of
// test/core/identification/reference_bounded_newton.py (the numpy reference):
// Marquardt-scaled Levenberg-Marquardt steps with an active set on the lower bounds
// spec["lower"], Nielsen's damping update, a step that would leave the physical bodies cut
// to 0.99 of the way to their boundary, until a step predicts a decrease below
// spec["decrease"] or after spec["max_iterations"]. The solution is written into spec["u"].
//
// Eigen only; the GIL is released during the minimisation.

#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include "_spec.hpp"

#include <Eigen/Cholesky>
#include <Eigen/Dense>
#include <Eigen/Eigenvalues>
#include <Eigen/LU>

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
using Matrix4 = Eigen::Matrix4d;
using Vector10 = Eigen::Matrix<double, 10, 1>;
using Matrix10 = Eigen::Matrix<double, 10, 10>;

namespace {

constexpr double kInf = std::numeric_limits<double>::infinity();
// mu of the first step: Madsen, Nielsen & Tingleff's tau for a start believed close to the
// minimum (the previous estimate, or the nominal)
constexpr double INITIAL_DAMPING = 1e-3;
// a step is taken when its actual decrease is this fraction of the predicted one
constexpr double ACCEPT = 1e-4;
// a coordinate within this of its bound (relative to 1 + |bound|) is on it
constexpr double AT_BOUND = 1e-12;
// the fraction of the way to the domain's boundary a step may go: the usual interior-point
// fraction (IPOPT's tau_min, Wachter & Biegler 2006)
constexpr double TO_BOUNDARY = 0.99;
// mu beyond which no step is found (the start is a minimum to rounding)
constexpr double MAX_DAMPING = 1e16;
constexpr int BODY = 10;  // inertial parameters per body
// the entry (ROWS[a], COLUMNS[a]) of E that coordinate a sets: the diagonal, then the
// strict lower triangle in numpy's tril_indices(4, -1) order
constexpr int ROWS[BODY] = {0, 1, 2, 3, 1, 2, 2, 3, 3, 3};
constexpr int COLUMNS[BODY] = {0, 1, 2, 3, 0, 0, 1, 0, 1, 2};

// Raised where the Python code's numpy raises LinAlgError; a ValueError in Python.
struct NotPositiveDefinite : std::invalid_argument {
  NotPositiveDefinite() : std::invalid_argument("a pseudo-inertia is not positive definite") {}
};

// ------------------------------------------------------------------ one body (inertial.py)
// The 4 x 4 pseudo-inertia of [m, mc_x, mc_y, mc_z, I_xx, I_xy, I_yy, I_xz, I_yz, I_zz].
Matrix4 pseudo_inertia(const double *x) {
  const double half = 0.5 * (x[4] + x[6] + x[9]);
  Matrix4 J;
  J << half - x[4], -x[5], -x[7], x[1],
       -x[5], half - x[6], -x[8], x[2],
       -x[7], -x[8], half - x[9], x[3],
       x[1], x[2], x[3], x[0];
  return J;
}

// The 10 parameters of a pseudo-inertia (linear in J: also its derivatives').
Vector10 inertial_from_pseudo(const Matrix4 &J) {
  const double trace = J(0, 0) + J(1, 1) + J(2, 2);
  Vector10 x;
  x << J(3, 3), J(0, 3), J(1, 3), J(2, 3), trace - J(0, 0), -J(0, 1), trace - J(1, 1),
      -J(0, 2), -J(1, 2), trace - J(2, 2);
  return x;
}

// sum_k g_k P_k with x_k = sum_rs P_k[r, s] J[r, s] (inertial_from_pseudo's entries).
Matrix4 contracted_map(const Vector10 &g) {
  Matrix4 G = Matrix4::Zero();
  G(3, 3) = g[0];
  G(0, 3) = g[1];
  G(1, 3) = g[2];
  G(2, 3) = g[3];
  G(1, 1) += g[4];
  G(2, 2) += g[4];
  G(0, 1) = -g[5];
  G(0, 0) += g[6];
  G(2, 2) += g[6];
  G(0, 2) = -g[7];
  G(1, 2) = -g[8];
  G(0, 0) += g[9];
  G(1, 1) += g[9];
  return G;
}

// E of the coordinates theta and the derivative of E's entry a by its coordinate.
Matrix4 factor_of(const double *theta, double step[BODY]) {
  Matrix4 E = Matrix4::Zero();
  for (int a = 0; a < BODY; ++a) {
    step[a] = a < 4 ? std::exp(theta[a]) : 1.0;
    E(ROWS[a], COLUMNS[a]) = a < 4 ? step[a] : theta[a];
  }
  return E;
}

// B = dx / d theta (10 x 10) of J = L0 E E^T L0^T (inertial._body_parameters).
Matrix10 parameter_derivative(const Matrix4 &L0, const double *theta, double step[BODY]) {
  const Matrix4 C = L0 * factor_of(theta, step);
  Matrix10 B;
  for (int a = 0; a < BODY; ++a) {
    const Matrix4 moved = (step[a] * L0.col(ROWS[a])) * C.col(COLUMNS[a]).transpose();
    B.col(a) = inertial_from_pseudo(moved + moved.transpose());
  }
  return B;
}

// The coordinates of one body's parameters x relative to L0 (inertial._body_coordinates);
// false where its pseudo-inertia is not positive definite.
bool coordinates_of(const Matrix4 &L0, const double *x, double *theta) {
  const auto lower = L0.triangularView<Eigen::Lower>();
  Matrix4 relative = lower.solve(lower.solve(pseudo_inertia(x)).transpose());
  relative = 0.5 * (relative + relative.transpose()).eval();
  Eigen::LLT<Matrix4> llt(relative);
  if (llt.info() != Eigen::Success) return false;
  const Matrix4 E = llt.matrixL();
  for (int a = 0; a < BODY; ++a) {
    const double entry = E(ROWS[a], COLUMNS[a]);
    if (a < 4 && !(entry > 0.0)) return false;
    theta[a] = a < 4 ? std::log(entry) : entry;
  }
  for (int a = 0; a < BODY; ++a)
    if (!std::isfinite(theta[a])) return false;
  return true;
}

// (gradient, Hessian) of |theta|^2 / 2 in one body's parameters (the reference's _body_prior).
void body_prior(const Matrix4 &L0, const double *theta, Vector10 &gradient, Matrix10 &hessian) {
  double step[BODY];
  const Matrix10 B = parameter_derivative(L0, theta, step);
  const Matrix10 inverse = B.partialPivLu().inverse();  // d theta / d x
  const Vector10 t = Eigen::Map<const Vector10>(theta);
  gradient = inverse.transpose() * t;
  const Matrix4 G = contracted_map(gradient);
  const Matrix4 S = G + G.transpose();
  Matrix10 second = Matrix10::Identity();
  for (int a = 0; a < BODY; ++a)
    for (int b = 0; b < BODY; ++b)
      if (COLUMNS[a] == COLUMNS[b])
        second(a, b) -= step[a] * step[b] * L0.col(ROWS[a]).dot(S * L0.col(ROWS[b]));
  const Vector10 along = B.transpose() * gradient;  // (g^T B)_a
  for (int a = 0; a < 4; ++a) second(a, a) -= along[a];
  hessian = inverse.transpose() * second * inverse;
  hessian = (0.5 * (hessian + hessian.transpose())).eval();
}

// ------------------------------------------------------------------ the objective
struct Objective {
  Eigen::Index joints, p, k, bodies, split, ends;
  const double *normal, *moment, *energy, *floor, *weights, *centre, *weight;
  double samples, independent, inverse_scale2;
  std::vector<Eigen::Index> columns;
  Vector x_start;
  std::vector<Matrix4> factors;
  // the last body parameters whose coordinates were found, and those (NaN: not physical)
  Vector last_bodies, last_theta;
  bool last_physical = false;

  Eigen::Map<const RowMajor> normal_of(Eigen::Index j) const {
    return Eigen::Map<const RowMajor>(normal + j * p * p, p, p);
  }

  Vector parameters(const Vector &u) const {
    Vector x = x_start;
    for (Eigen::Index i = 0; i < k; ++i) x[columns[i]] = u[i];
    return x;
  }

  // The bodies' coordinates at u (cached); false where some body is not physical.
  bool coordinates(const Vector &u) {
    if (last_bodies.size() == split && last_bodies == u.head(split)) return last_physical;
    last_bodies = u.head(split);
    last_theta.resize(split);
    last_physical = true;
    for (Eigen::Index b = 0; b < bodies && last_physical; ++b)
      last_physical = coordinates_of(factors[b], u.data() + BODY * b,
                                     last_theta.data() + BODY * b);
    return last_physical;
  }

  // Per-joint residual variance of x; ``product`` (joints x p) gets normal_j x.
  Vector variance(const Vector &x, Matrix &product) const {
    Vector result(joints);
    product.resize(joints, p);
    for (Eigen::Index j = 0; j < joints; ++j) {
      product.row(j) = (normal_of(j) * x).transpose();
      const Eigen::Map<const Vector> m(moment + j * p, p);
      const double rss = (product.row(j).transpose() - 2.0 * m).dot(x) + energy[j];
      result[j] = std::max(rss, 0.0) / samples + floor[j];
    }
    return result;
  }

  double cost(const Vector &u) {
    Matrix product;
    const Vector var = variance(parameters(u), product);
    double total = 0.0;
    if (weights == nullptr) {
      for (Eigen::Index j = 0; j < joints; ++j) total += std::log(var[j]);
      total *= 0.5 * independent;
    } else {
      for (Eigen::Index j = 0; j < joints; ++j) total += weights[j] * (var[j] - floor[j]);
      total *= 0.5 * samples;
    }
    double tail = 0.0;
    for (Eigen::Index i = ends; i < k; ++i)
      tail += weight[i - ends] * (u[i] - centre[i - ends]) * (u[i] - centre[i - ends]);
    total += 0.5 * tail;
    if (split > 0) {
      if (!coordinates(u)) return kInf;
      total += 0.5 * last_theta.squaredNorm() * inverse_scale2;
    }
    return std::isfinite(total) ? total : kInf;
  }

  void derivatives(const Vector &u, Vector &gradient, Matrix &hessian) {
    Matrix product;
    const Vector x = parameters(u);
    const Vector var = variance(x, product);
    gradient.setZero(k);
    hessian.setZero(k, k);
    for (Eigen::Index j = 0; j < joints; ++j) {
      const double gain = weights == nullptr ? independent / (samples * var[j]) : weights[j];
      const auto N = normal_of(j);
      for (Eigen::Index a = 0; a < k; ++a) {
        gradient[a] += gain * (product(j, columns[a]) - moment[j * p + columns[a]]);
        for (Eigen::Index b = 0; b < k; ++b) hessian(a, b) += gain * N(columns[a], columns[b]);
      }
    }
    for (Eigen::Index i = ends; i < k; ++i) {
      gradient[i] += weight[i - ends] * (u[i] - centre[i - ends]);
      hessian(i, i) += weight[i - ends];
    }
    if (split > 0) {
      if (!coordinates(u)) throw NotPositiveDefinite();
      Vector10 g;
      Matrix10 h;
      for (Eigen::Index b = 0; b < bodies; ++b) {
        body_prior(factors[b], last_theta.data() + BODY * b, g, h);
        gradient.segment<BODY>(BODY * b) += g * inverse_scale2;
        hessian.block<BODY, BODY>(BODY * b, BODY * b) += h * inverse_scale2;
      }
    }
  }

  // The largest t >= 0 with every body of u + t d physical (the reference's _reach).
  double reach(const Vector &u, const Vector &d) const {
    if (split == 0) return kInf;
    double largest = -kInf;
    for (Eigen::Index b = 0; b < bodies; ++b) {
      Eigen::LLT<Matrix4> llt(pseudo_inertia(u.data() + BODY * b));
      if (llt.info() != Eigen::Success) throw NotPositiveDefinite();
      const auto L = llt.matrixL();
      Matrix4 moved = L.solve(Matrix4(L.solve(pseudo_inertia(d.data() + BODY * b)).transpose()));
      moved = (-0.5 * (moved + moved.transpose())).eval();
      Eigen::SelfAdjointEigenSolver<Matrix4> eigen(moved, Eigen::EigenvaluesOnly);
      largest = std::max(largest, eigen.eigenvalues()[3]);
    }
    return largest > 0 ? 1.0 / largest : kInf;
  }
};

// ------------------------------------------------------------------ bounded Newton
// The damped Newton step with the coordinates ``held`` kept and those that would cross
// their bound put on it (the reference's _step); false where the damped Hessian is not PD.
bool newton_step(const Matrix &H, const Vector &D, const Vector &g, const Vector &u,
                 const Vector &lower, const std::vector<bool> &held, double mu, Vector &step) {
  const Eigen::Index n = u.size();
  step.setZero(n);
  std::vector<bool> fixed = held;
  for (Eigen::Index round = 0; round < n; ++round) {
    std::vector<Eigen::Index> free;
    for (Eigen::Index i = 0; i < n; ++i)
      if (!fixed[i]) free.push_back(i);
    const Eigen::Index m = static_cast<Eigen::Index>(free.size());
    Matrix scaled(m, m);
    Vector right(m);
    for (Eigen::Index a = 0; a < m; ++a) {
      for (Eigen::Index b = 0; b < m; ++b)
        scaled(a, b) = H(free[a], free[b]) / (D[free[a]] * D[free[b]]);
      scaled(a, a) += mu;
      double coupled = 0.0;
      for (Eigen::Index i = 0; i < n; ++i)
        if (fixed[i]) coupled += H(free[a], i) * step[i];
      right[a] = (g[free[a]] + coupled) / D[free[a]];
    }
    Eigen::LLT<Matrix> llt(scaled);
    if (llt.info() != Eigen::Success) return false;
    const Vector solved = llt.solve(right);
    bool crossing = false;
    for (Eigen::Index a = 0; a < m; ++a) step[free[a]] = -solved[a] / D[free[a]];
    for (Eigen::Index a = 0; a < m; ++a) {
      const Eigen::Index i = free[a];
      if (u[i] + step[i] < lower[i]) {
        step[i] = lower[i] - u[i];
        fixed[i] = true;
        crossing = true;
      }
    }
    if (!crossing) return true;
  }
  return true;
}

// The reference's minimize on the objective from ``u`` (projected onto the bounds).
Vector minimize(Objective &objective, Vector u, const Vector &lower, double decrease,
                long max_iterations) {
  const Eigen::Index n = u.size();
  u = u.cwiseMax(lower);
  double f = objective.cost(u);
  if (!std::isfinite(f))
    throw std::invalid_argument("the start is outside the objective's domain");
  Vector bound(n);
  for (Eigen::Index i = 0; i < n; ++i)
    bound[i] = lower[i] + AT_BOUND * (1.0 + (std::isfinite(lower[i]) ? std::abs(lower[i]) : 0.0));
  double mu = INITIAL_DAMPING, growth = 2.0;
  Vector g, step, D(n);
  Matrix H;
  std::vector<bool> held(n);
  for (long iteration = 1; iteration <= max_iterations; ++iteration) {
    objective.derivatives(u, g, H);
    bool moving = false;
    for (Eigen::Index i = 0; i < n; ++i) {
      held[i] = u[i] <= bound[i] && g[i] > 0;
      moving = moving || (!held[i] && g[i] != 0.0);
    }
    if (!moving) break;  // a stationary point on its bounds
    for (Eigen::Index i = 0; i < n; ++i) D[i] = std::sqrt(std::max(std::abs(H(i, i)), 1e-300));
    double f_new, predicted;
    while (true) {
      const bool found = newton_step(H, D, g, u, lower, held, mu, step);
      f_new = found ? objective.cost(u + step) : kInf;
      if (found && !std::isfinite(f_new)) {
        step *= std::min(1.0, TO_BOUNDARY * objective.reach(u, step));
        f_new = objective.cost(u + step);
      }
      predicted = found ? -(g.dot(step) + 0.5 * step.dot(H * step)) : 0.0;
      if (!(predicted > 0)) f_new = kInf;
      if (std::isfinite(f_new) && f - f_new > ACCEPT * predicted) break;
      mu *= growth;
      growth *= 2.0;
      if (mu > MAX_DAMPING) return u;
    }
    const double ratio = (f - f_new) / predicted;
    u = (u + step).cwiseMax(lower);
    f = f_new;
    const double cube = 2.0 * ratio - 1.0;
    mu *= std::max(1.0 / 3.0, 1.0 - cube * cube * cube);
    growth = 2.0;
    if (predicted < decrease) break;
  }
  return u;
}

// ------------------------------------------------------------------ the call
void maximum(PyObject *spec) {
  if (!PyDict_Check(spec)) throw std::invalid_argument("spec must be a dict");
  Objective objective;
  const Py_ssize_t joints = integer(spec, "joints"), p = integer(spec, "p"),
                   bodies = integer(spec, "bodies"), ends = integer(spec, "ends"),
                   k = PyObject_Length(item(spec, "columns"));
  if (k < 0) throw PythonError();
  const Float64Buffer columns_in(spec, "columns", {k});
  if (joints < 1 || p < 1 || bodies < 0 || k < 1 || ends < 0 || ends > k ||
      (ends != 0 && ends != BODY * bodies))
    throw std::invalid_argument("joints, p, columns >= 1; ends 0 or 10 per body");
  const Py_ssize_t tail = k - ends;
  const Float64Buffer normal(spec, "normal", {joints, p, p}),
      moment(spec, "moment", {joints, p}), energy(spec, "energy", {joints}),
      floor(spec, "floor", {joints}),
      x_start(spec, "x_start", {p}), centre(spec, "centre", {tail}),
      weight(spec, "weight", {tail}), factors(spec, "factors", {bodies, 4, 4}),
      lower(spec, "lower", {k}), out(spec, "u", {k}, true);
  std::unique_ptr<Float64Buffer> weights;
  if (item(spec, "weights") != Py_None)
    weights = std::make_unique<Float64Buffer>(spec, "weights", std::vector<Py_ssize_t>{joints});
  objective.joints = joints;
  objective.p = p;
  objective.k = k;
  objective.bodies = ends > 0 ? bodies : 0;
  objective.split = ends;
  objective.ends = ends;
  objective.normal = normal.data();
  objective.moment = moment.data();
  objective.energy = energy.data();
  objective.floor = floor.data();
  objective.weights = weights ? weights->data() : nullptr;
  objective.centre = centre.data();
  objective.weight = weight.data();
  objective.samples = number(spec, "samples");
  objective.independent = number(spec, "independent");
  const double scale = number(spec, "prior_scale");
  objective.inverse_scale2 = 1.0 / (scale * scale);
  objective.x_start = Eigen::Map<const Vector>(x_start.data(), p);
  for (Py_ssize_t i = 0; i < k; ++i) {
    const double column = columns_in.data()[i];
    if (!(column >= 0 && column < p && column == std::floor(column)))
      throw std::invalid_argument("columns: indices of x");
    objective.columns.push_back(static_cast<Eigen::Index>(column));
  }
  for (Py_ssize_t b = 0; b < bodies; ++b)
    objective.factors.push_back(Eigen::Map<const Eigen::Matrix<double, 4, 4, Eigen::RowMajor>>(
        factors.data() + 16 * b));
  const double decrease = number(spec, "decrease");
  const long max_iterations = integer(spec, "max_iterations");
  Vector start(k);
  for (Py_ssize_t i = 0; i < k; ++i) start[i] = objective.x_start[objective.columns[i]];
  const Vector bounds = Eigen::Map<const Vector>(lower.data(), k);
  std::string error;
  bool value_error = false;
  Vector u;
  Py_BEGIN_ALLOW_THREADS
  try {
    u = minimize(objective, start, bounds, decrease, max_iterations);
  } catch (const std::invalid_argument &exception) {
    error = exception.what();
    value_error = true;
  } catch (const std::exception &exception) {
    error = exception.what();
  }
  Py_END_ALLOW_THREADS
  if (!error.empty()) {
    PyErr_SetString(value_error ? PyExc_ValueError : PyExc_RuntimeError, error.c_str());
    throw PythonError();
  }
  Eigen::Map<Vector>(out.data(), k) = u;
}

PyObject *maximum_pass(PyObject *, PyObject *spec) { return guarded(maximum, spec); }

PyMethodDef methods[] = {
    {"maximum", maximum_pass, METH_O,
     "maximum(spec): the MAP coordinates u = x[columns] of one regression into spec['u'] "
     "(see paramlearn_ros.core.identification.posterior.maximum)."},
    {nullptr, nullptr, 0, nullptr}};

PyModuleDef module = {PyModuleDef_HEAD_INIT, "_posterior",
                      "The identification's MAP (paramlearn_ros.core.identification.posterior).",
                      -1, methods, nullptr, nullptr, nullptr, nullptr};

}  // namespace

PyMODINIT_FUNC PyInit__posterior() { return PyModule_Create(&module); }
