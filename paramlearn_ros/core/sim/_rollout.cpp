// The step loop of paramlearn_ros.core.sim.simulation.simulate in C++ (a CPython extension).
//
// run(spec) integrates one trial in place in the numpy arrays of the dict ``spec`` (built by
// simulation.simulate, which documents the equations): the controller's computed torque
// (eqn 16: rnea + viscous + Coulomb compensation, PD feedback on the measured state), effort
// saturation, the actuators' delay and first-order lag, the encoder noise (drawn in Python)
// and the velocity filter, and the plant: the explicit ABA step (eqn 2), the implicit Coulomb
// step (Newton's method with a backtracking line search), a classical Runge-Kutta step (a
// plant whose integrator is 'rk4') or one mj_step of a MuJoCo model.
// Every array operation keeps the order of the numpy expressions it replaces, so the trial
// matches the Python loop to rounding. The GIL is released during the loop. The module is
// plain CPython; boost.python's converter registry (filled by ``import pinocchio``) gives the
// pinocchio::Model inside a pinocchio.Model, and MjModel/MjData._address the MuJoCo structs.

#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include "_spec.hpp"

#include <pinocchio/multibody.hpp>
#include <pinocchio/algorithm/aba.hpp>
#include <pinocchio/algorithm/rnea.hpp>

#define NPY_NO_DEPRECATED_API NPY_2_0_API_VERSION
#define NPY_TARGET_VERSION NPY_2_0_API_VERSION
#include <numpy/ndarraytypes.h>
#include <numpy/dtype_api.h>

#include <boost/python/converter/from_python.hpp>
#include <boost/python/converter/registered.hpp>
#include <mujoco/mujoco.h>

#include <cmath>
#include <cstdio>
#include <memory>
#include <stdexcept>
#include <string>
#include <vector>

using Vector = Eigen::VectorXd;
using Row = Eigen::Map<Vector>;

namespace {

constexpr int MAX_NEWTON = 50;  // of the Coulomb step, then a FloatingPointError

// A new reference, released at the end of the scope.
class Owned {
 public:
  explicit Owned(PyObject *object) : object_(object) {
    if (!object_) throw PythonError();
  }
  ~Owned() { Py_DECREF(object_); }
  Owned(const Owned &) = delete;
  Owned &operator=(const Owned &) = delete;
  PyObject *get() const { return object_; }

 private:
  PyObject *object_;
};

long integer(PyObject *value) {
  const long result = PyLong_AsLong(value);
  if (result == -1 && PyErr_Occurred()) throw PythonError();
  return result;
}

bool flag(PyObject *spec, const char *key) {
  const int value = PyObject_IsTrue(item(spec, key));
  if (value < 0) throw PythonError();
  return value;
}

// A C-contiguous float64 array (numpy) of a given shape (cols < 0: a vector), held for the
// call.
class Array {
 public:
  Array(PyObject *array, const std::string &name, Py_ssize_t rows, Py_ssize_t cols,
        bool writable = false)
      : cols_(cols) {
    int flags = PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | (writable ? PyBUF_WRITABLE : 0);
    if (PyObject_GetBuffer(array, &view_, flags) != 0) throw PythonError();
    const bool matrix = cols >= 0;
    const bool shaped = view_.ndim == (matrix ? 2 : 1) && view_.shape[0] == rows &&
                        (!matrix || view_.shape[1] == cols);
    if (std::string(view_.format) != "d" || !shaped) {
      PyBuffer_Release(&view_);
      throw std::invalid_argument(name + ": expected a float64 array of shape (" +
                                  std::to_string(rows) +
                                  (matrix ? ", " + std::to_string(cols) : "") + ")");
    }
  }
  ~Array() { PyBuffer_Release(&view_); }
  Array(const Array &) = delete;
  Array &operator=(const Array &) = delete;

  double *data() const { return static_cast<double *>(view_.buf); }
  Row row(Py_ssize_t k) const { return Row(data() + k * cols_, cols_); }
  Row vector() const { return Row(data(), view_.shape[0]); }
  double operator[](Py_ssize_t k) const { return data()[k]; }

 private:
  Py_buffer view_;
  Py_ssize_t cols_;
};

// sum(x * y) in index order.
double dot(const Vector &x, const Vector &y) {
  double sum = 0.0;
  for (Eigen::Index j = 0; j < x.size(); ++j) sum += x[j] * y[j];
  return sum;
}

// The layout of numpy's "numpy_1.24_ufunc_call_info" capsule (ufunc._get_strided_loop).
struct UfuncCallInfo {
  PyArrayMethod_StridedLoop *strided_loop;
  PyArrayMethod_Context *context;
  NpyAuxData *auxdata;
  npy_bool requires_pyapi;
  npy_bool no_floatingpoint_errors;
};

// np.tanh itself, element-wise, through its float64 strided loop (simulation._TANH): the C
// library's tanh differs from numpy's SIMD one by an ulp for about a quarter of the
// arguments, which the backward differences of a noisy encoder amplify by 1 / h^2.
class Tanh {
 public:
  explicit Tanh(PyObject *capsule)
      : info_(static_cast<const UfuncCallInfo *>(
            PyCapsule_GetPointer(capsule, "numpy_1.24_ufunc_call_info"))) {
    if (!info_) throw PythonError();
    if (!info_->strided_loop || info_->requires_pyapi)
      throw std::invalid_argument("tanh: expected np.tanh's float64 loop (simulation._TANH)");
  }

  Vector operator()(const Vector &x) const {
    Vector y(x.size());
    into(x, y);
    return y;
  }

  // tanh(x) into y (of x's size: no allocation).
  void into(const Vector &x, Vector &y) const {
    y.resize(x.size());
    char *const data[2] = {reinterpret_cast<char *>(const_cast<double *>(x.data())),
                           reinterpret_cast<char *>(y.data())};
    const npy_intp size[1] = {x.size()}, strides[2] = {sizeof(double), sizeof(double)};
    if (info_->strided_loop(info_->context, data, size, strides, info_->auxdata) != 0)
      throw std::runtime_error("np.tanh's loop failed");
  }

 private:
  const UfuncCallInfo *info_;
};

// numpy's logaddexp(y, -y) = log(exp(y) + exp(-y)), element-wise.
Vector log_cosh2(const Vector &y) {
  Vector out(y.size());
  for (Eigen::Index j = 0; j < y.size(); ++j) {
    const double x = y[j], z = -y[j];
    if (x == z) {
      out[j] = x + M_LN2;
    } else {
      const double difference = x - z;
      if (difference > 0)
        out[j] = x + std::log1p(std::exp(-difference));
      else if (difference <= 0)
        out[j] = z + std::log1p(std::exp(difference));
      else
        out[j] = difference;  // NaN
    }
  }
  return out;
}

bool any_nonzero(const Vector &x) { return (x.array() != 0.0).any(); }

// The shape of each joint's Coulomb friction law c s(y): s = tanh, or for the joints flagged
// ``saturated`` s = clip(y, -1, 1) (a linear zone, then saturated). Also its derivative
// (``slope``, from s itself) and the potential whose derivative s is (``potential``:
// log(e^y + e^-y), or y^2 / 2 inside the linear zone and |y| - 1/2 outside).
class FrictionShape {
 public:
  FrictionShape(const Tanh &tanh, const Vector &saturated)
      : tanh_(tanh), saturated_(saturated), any_(any_nonzero(saturated)) {}

  Vector operator()(const Vector &y) const {
    Vector s(y.size());
    into(y, s);
    return s;
  }

  // s(y) into ``s`` (no allocation at y's size).
  void into(const Vector &y, Vector &s) const {
    tanh_.into(y, s);
    if (any_)
      for (Eigen::Index j = 0; j < y.size(); ++j)
        if (saturated_[j] != 0.0) s[j] = std::min(1.0, std::max(-1.0, y[j]));
  }

  // d (gain c s(y)) / dy * ... : ``stiffness`` times s'(y), given s = s(y), into ``slope``.
  void slope_into(const Vector &stiffness, const Vector &s, Vector &slope) const {
    slope = stiffness - stiffness.cwiseProduct(s).cwiseProduct(s);
    if (any_)
      for (Eigen::Index j = 0; j < s.size(); ++j)
        if (saturated_[j] != 0.0) slope[j] = std::abs(s[j]) < 1.0 ? stiffness[j] : 0.0;
  }

  Vector potential(const Vector &y) const {
    Vector out = log_cosh2(y);
    if (any_)
      for (Eigen::Index j = 0; j < y.size(); ++j)
        if (saturated_[j] != 0.0)
          out[j] = std::abs(y[j]) <= 1.0 ? 0.5 * y[j] * y[j] : std::abs(y[j]) - 0.5;
    return out;
  }

 private:
  const Tanh &tanh_;
  const Vector saturated_;
  const bool any_;
};

// Pinocchio's algorithms on Eigen::Ref arguments: the instantiations libpinocchio_default
// holds (extern templates), the very code pin.rnea and pin.aba run; other argument types
// would instantiate them over the whole joint variant here (a minute of compile time).
// Distinct names: argument-dependent lookup would prefer pinocchio's templates.
using In = Eigen::Ref<const Vector>;

const Vector &inverse_dynamics(const pinocchio::Model &model, pinocchio::Data &data,
                               const In &q, const In &qd, const In &qdd) {
  return pinocchio::rnea(model, data, q, qd, qdd);
}

const Vector &forward_dynamics(const pinocchio::Model &model, pinocchio::Data &data,
                               const In &q, const In &qd, const In &tau) {
  return pinocchio::aba(model, data, q, qd, tau);
}

const Vector &nonlinear_effects(const pinocchio::Model &model, pinocchio::Data &data,
                                const In &q, const In &qd) {
  return pinocchio::nonLinearEffects(model, data, q, qd);
}

// The plant's acceleration over a step with its Coulomb friction at the velocity the step
// ends with, each joint's ``lead`` [s] further on (simulation's Coulomb step, backward Euler
// in the friction), smoothed at each joint's ``velocity`` [rad/s].
class CoulombStep {
 public:
  CoulombStep(const pinocchio::Model &model, const Vector &coulomb, const Vector &velocity,
              const Vector &lead, const FrictionShape &shape)
      : model_(model), data_(model), stiff_(model), stiff_data_(stiff_),
        armature_(model.armature), coulomb_(coulomb), velocity_(velocity), lead_(lead),
        largest_(coulomb.maxCoeff()), shape_(shape) {}

  // The step's acceleration (the class's vectors hold each quantity of the Newton
  // iterations, allocated once: a step allocates nothing while it converges at once).
  const Vector &operator()(const Row &q, const Row &qd, const Vector &drive, double h,
                           const Vector *guess) {
    gain_ = (lead_.array() + h).matrix().cwiseQuotient(velocity_);
    stiffness_ = gain_.cwiseProduct(coulomb_);
    // the holding torque n(q, qd) (an RNEA pass) is computed when first needed: for the
    // merit, or for the tolerance 1e-12 (|drive| + |holding| + largest Coulomb) where the
    // residual does not meet it without the holding term (never larger, rounding being
    // monotonic): most steps converge at the first check (planar4 identified on MuJoCo:
    // 79 %) and need none
    bool held = false;
    auto holding_torque = [&]() -> const Vector & {
      if (!held) holding_ = nonlinear_effects(model_, data_, q, qd);
      held = true;
      return holding_;
    };
    const double scale = drive.cwiseAbs().maxCoeff();
    auto converged = [&](double squared) {
      double tolerance = 1e-12 * (scale + largest_);
      if (squared <= tolerance * tolerance) return true;
      tolerance = 1e-12 * (scale + holding_torque().cwiseAbs().maxCoeff() + largest_);
      return squared <= tolerance * tolerance;
    };
    y0_ = qd.cwiseQuotient(velocity_);
    if (guess)
      a_ = *guess;
    else
      a_.setZero(qd.size());
    y_ = y0_ + gain_.cwiseProduct(a_);
    shape_.into(y_, t_);
    double potential = 0.0, new_potential = 0.0;
    bool started = false;
    for (int iteration = 0; iteration < MAX_NEWTON; ++iteration) {
      shape_.slope_into(stiffness_, t_, slope_);
      stiff_.armature = armature_ + slope_;
      argument_ = drive - coulomb_.cwiseProduct(t_) + slope_.cwiseProduct(a_);
      target_ = forward_dynamics(stiff_, stiff_data_, q, qd, argument_);
      trial_ = target_;
      double length = 1.0;
      while (true) {
        torque_ = inverse_dynamics(model_, data_, q, qd, trial_);
        y_ = y0_ + gain_.cwiseProduct(trial_);
        shape_.into(y_, t_);
        new_residual_ = torque_ + coulomb_.cwiseProduct(t_) - drive;
        if (converged(dot(new_residual_, new_residual_))) return trial_;
        if (!started) {
          start_ = inverse_dynamics(model_, data_, q, qd, a_);
          y_start_ = y0_ + gain_.cwiseProduct(a_);
          shape_.into(y_start_, s_start_);
          residual_ = start_ + coulomb_.cwiseProduct(s_start_) - drive;
          potential = merit(a_, start_, y_start_, holding_torque(), drive, gain_);
          started = true;
        }
        new_potential = merit(trial_, torque_, y_, holding_torque(), drive, gain_);
        if (!std::isfinite(new_potential) || length < 1e-9) return trial_;
        if (new_potential <= potential + 1e-4 * length * dot(residual_, target_ - a_)) break;
        length *= 0.5;
        trial_ = a_ + length * (target_ - a_);
      }
      a_ = trial_;
      residual_ = new_residual_;
      potential = new_potential;
    }
    char message[200];
    std::snprintf(message, sizeof message,
                  "the Coulomb friction step did not converge in %d Newton iterations "
                  "(residual %.3g N m)", MAX_NEWTON, std::sqrt(dot(residual_, residual_)));
    throw std::range_error(message);
  }

 private:
  // The potential whose gradient in a is the step's residual (plus a constant).
  double merit(const Vector &a, const Vector &torque, const Vector &y, const Vector &holding,
               const Vector &drive, const Vector &gain) const {
    return dot(a, 0.5 * (torque + holding) - drive) +
           dot(coulomb_.cwiseQuotient(gain), shape_.potential(y));
  }

  const pinocchio::Model &model_;
  pinocchio::Data data_;
  pinocchio::Model stiff_;
  pinocchio::Data stiff_data_;
  const Vector armature_, coulomb_, velocity_, lead_;
  const double largest_;
  const FrictionShape &shape_;
  Vector gain_, stiffness_, holding_, y0_, a_, y_, t_, slope_, argument_, target_, trial_,
      torque_, new_residual_, start_, y_start_, s_start_, residual_;
};

// A MuJoCo model and data (from MjModel._address and MjData._address) and the dof of each
// joint: the plant's state lives in qpos, qvel at those indices.
struct Mujoco {
  mjModel *model;
  mjData *data;
  std::vector<int> dofs;
  Vector coulomb, velocity;  // Coulomb friction [N m] and its smoothing [rad/s]
};

// What the loop reads and writes, from the spec dict.
struct Trial {
  Trial(PyObject *spec, Py_ssize_t steps, Py_ssize_t n)
      : h(item(spec, "h"), "h", steps, -1),
        feedforward(item(spec, "feedforward"), "feedforward", steps, n),
        q_ref(item(spec, "q_ref"), "q_ref", steps + 1, n),
        qd_ref(item(spec, "qd_ref"), "qd_ref", steps + 1, n),
        effort(item(spec, "effort"), "effort", n, -1),
        lower(item(spec, "lower"), "lower", n, -1),
        upper(item(spec, "upper"), "upper", n, -1),
        beyond(item(spec, "beyond"), "beyond", 2, n, true),
        q(item(spec, "q"), "q", steps + 1, n, true),
        qd(item(spec, "qd"), "qd", steps + 1, n, true),
        qdd(item(spec, "qdd"), "qdd", steps, n, true),
        tau(item(spec, "tau"), "tau", steps, n, true) {}
  Array h, feedforward, q_ref, qd_ref, effort, lower, upper;
  Array beyond;  // per joint, the steps whose demand exceeds the effort limit (row 0) and
                 // whose next position is outside [lower, upper] (row 1)
  Array q, qd, qdd, tau;
};

struct Options {
  double kp, kd, omega;
  bool feedback, saturate;
  long delay;
};

struct Controller {
  Controller(const pinocchio::Model &model, const Vector &viscous, const Vector &coulomb,
             const Vector &velocity, const Tanh &tanh, const Vector &saturated)
      : model(model), data(model), viscous(viscous), coulomb(coulomb), velocity(velocity),
        shape(tanh, saturated), rubs(any_nonzero(viscous)), sticks(any_nonzero(coulomb)) {}
  const pinocchio::Model &model;
  pinocchio::Data data;
  const Vector viscous, coulomb, velocity;  // Coulomb smoothing [rad/s]
  const FrictionShape shape;
  const bool rubs, sticks;
};

struct Plant {
  Plant(const pinocchio::Model &model, const Vector &viscous, const Vector &coulomb,
        const Vector &velocity, const Vector &lead, const Tanh &tanh, const Vector &saturated,
        bool runge_kutta)
      : model(model), data(model), viscous(viscous), coulomb(coulomb), velocity(velocity),
        lead(lead), shape(tanh, saturated), rubs(any_nonzero(viscous)),
        sticks(any_nonzero(coulomb)), runge_kutta(runge_kutta),
        step(model, coulomb, velocity, lead, shape), a1(model.nv), a2(model.nv), a3(model.nv),
        a4(model.nv), v2(model.nv), v3(model.nv), v4(model.nv), stage_q(model.nq),
        stage_drive(model.nv) {}
  const pinocchio::Model &model;
  pinocchio::Data data;
  const Vector viscous, coulomb, velocity, lead;  // Coulomb smoothing [rad/s], lead [s]
  const FrictionShape shape;
  const bool rubs, sticks, runge_kutta;
  CoulombStep step;
  // a Runge-Kutta step's stages (runge_kutta_step)
  Vector a1, a2, a3, a4, v2, v3, v4, stage_q, stage_drive;
};

// The plant's acceleration [rad/s^2] at (q, qd) under the held torque ``force`` less its
// viscous friction at qd (eqn 2), into ``out``.
void plant_acceleration(Plant &plant, const In &q, const In &qd, const Vector &force,
                        Vector &out) {
  if (plant.rubs) {
    plant.stage_drive = force - plant.viscous.cwiseProduct(qd);
    out = forward_dynamics(plant.model, plant.data, q, qd, plant.stage_drive);
  } else {
    out = forward_dynamics(plant.model, plant.data, q, qd, force);
  }
}

// One classical Runge-Kutta step of the plant under the torque ``force`` held over it (the
// stages in the plant's vectors, allocated once).
void runge_kutta_step(Plant &plant, const In &q, const In &qd, const Vector &force, double h,
                      Row q_next, Row qd_next) {
  Vector &a1 = plant.a1, &a2 = plant.a2, &a3 = plant.a3, &a4 = plant.a4, &v2 = plant.v2,
         &v3 = plant.v3, &v4 = plant.v4, &stage = plant.stage_q;
  plant_acceleration(plant, q, qd, force, a1);
  v2 = qd + (0.5 * h) * a1;
  stage = q + (0.5 * h) * qd;
  plant_acceleration(plant, stage, v2, force, a2);
  v3 = qd + (0.5 * h) * a2;
  stage = q + (0.5 * h) * v2;
  plant_acceleration(plant, stage, v3, force, a3);
  v4 = qd + h * a3;
  stage = q + h * v3;
  plant_acceleration(plant, stage, v4, force, a4);
  q_next = q + (h / 6.0) * (qd + 2.0 * v2 + 2.0 * v3 + v4);
  qd_next = qd + (h / 6.0) * (a1 + 2.0 * a2 + 2.0 * a3 + a4);
}

// The trial's loop (the GIL released): noise, filter, lag and the plant as given. The
// vectors of a step are allocated once; Eigen evaluates each expression element by element
// in the order of the numpy one.
void integrate(Trial &trial, const Options &options, Controller &controller, Plant *plant,
               Mujoco *mujoco, const Array *encoder_noise, const Array *q_meas,
               const Array *qd_meas, const Array *lag, const Vector &held, const Tanh &tanh,
               Py_ssize_t steps) {
  using ConstRow = Eigen::Map<const Vector>;
  const Eigen::Index n = held.size();
  Vector first = trial.qd.row(0), second = first, applied = held;
  Vector raw(n), u(n), tau(n), drive(n), qdd(n), force(n), last(n);
  const Row effort = trial.effort.vector(), lower = trial.lower.vector(),
            upper = trial.upper.vector();
  Row saturations = trial.beyond.row(0), outside = trial.beyond.row(1);
  for (Py_ssize_t k = 0; k < steps; ++k) {
    const double h = trial.h[k];
    const Row q = trial.q.row(k), qd = trial.qd.row(k);
    const double *measured = q.data(), *measured_velocity = qd.data();
    if (encoder_noise) {
      Row q_k = q_meas->row(k), qd_k = qd_meas->row(k);
      q_k = q + encoder_noise->row(k);
      if (k)
        qd_k = (q_k - q_meas->row(k - 1)) / trial.h[k - 1];
      else
        qd_k = qd;
      measured = q_k.data();
      measured_velocity = qd_k.data();
      if (options.omega > 0 && k) {  // the velocity filter: two first-order stages
        const double a = std::exp(-options.omega * trial.h[k - 1]);
        first = a * first + (1.0 - a) * qd_k;
        second = a * second + (1.0 - a) * first;
        measured_velocity = second.data();
      }
    }
    const ConstRow q_k(measured, n), qd_k(measured_velocity, n);
    if (options.feedback)
      u = trial.feedforward.row(k) + options.kp * (trial.q_ref.row(k) - q_k) +
          options.kd * (trial.qd_ref.row(k) - qd_k);
    else
      u = trial.feedforward.row(k);
    tau = inverse_dynamics(controller.model, controller.data, q_k, qd_k, u);  // eqn 16
    if (controller.rubs) tau = tau + controller.viscous.cwiseProduct(qd_k);
    if (controller.sticks)
      tau = tau + controller.coulomb.cwiseProduct(
                      controller.shape(qd_k.cwiseQuotient(controller.velocity)));
    for (Eigen::Index j = 0; j < n; ++j)
      if (std::abs(tau[j]) > effort[j]) saturations[j] += 1.0;
    if (options.saturate) {
      for (Eigen::Index j = 0; j < n; ++j) {  // NaN stays NaN, as np.minimum
        if (tau[j] < -effort[j]) tau[j] = -effort[j];
        if (tau[j] > effort[j]) tau[j] = effort[j];
      }
    }
    trial.tau.row(k) = tau;
    if (options.delay > 0 || lag) {
      if (k >= options.delay)
        raw = trial.tau.row(k - options.delay);
      else
        raw = held;
      if (lag) {
        const double a = (*lag)[k];
        applied = a * applied + (1.0 - a) * raw;
        tau = applied;
      } else {
        tau = raw;
      }
    }
    if (mujoco) {
      if (mujoco->coulomb.size())
        force = tau - mujoco->coulomb.cwiseProduct(tanh(qd.cwiseQuotient(mujoco->velocity)));
      else
        force = tau;
      mjData *data = mujoco->data;
      for (Eigen::Index j = 0; j < n; ++j) {
        const int dof = mujoco->dofs[j];
        data->qpos[dof] = q[j];
        data->qvel[dof] = qd[j];
        data->qfrc_applied[dof] = force[j];
      }
      mujoco->model->opt.timestep = h;
      mj_step(mujoco->model, data);
      Row q_next = trial.q.row(k + 1), qd_next = trial.qd.row(k + 1);
      for (Eigen::Index j = 0; j < n; ++j) {
        q_next[j] = data->qpos[mujoco->dofs[j]];
        qd_next[j] = data->qvel[mujoco->dofs[j]];
      }
      trial.qdd.row(k) = (qd_next - qd) / h;
    } else {
      if (plant->rubs)
        drive = tau - plant->viscous.cwiseProduct(qd);
      else
        drive = tau;
      if (plant->sticks) {
        if (k) last = trial.qdd.row(k - 1);
        qdd = plant->step(q, qd, drive, h, k ? &last : nullptr);
      } else if (!plant->runge_kutta) {
        qdd = forward_dynamics(plant->model, plant->data, q, qd, drive);  // eqn 2
      }
      if (plant->runge_kutta) {
        // the continuous plant under the held torque, less its Coulomb friction of the
        // Coulomb step (held too: too stiff for an explicit stage)
        if (plant->sticks)
          force = tau - plant->coulomb.cwiseProduct(
                            plant->shape((qd + (plant->lead.array() + h).matrix()
                                                    .cwiseProduct(qdd))
                                             .cwiseQuotient(plant->velocity)));
        else
          force = tau;
        runge_kutta_step(*plant, q, qd, force, h, trial.q.row(k + 1), trial.qd.row(k + 1));
        trial.qdd.row(k) = (trial.qd.row(k + 1) - qd) / h;
      } else {
        trial.qdd.row(k) = qdd;
        const double half = 0.5 * h * h;
        trial.q.row(k + 1) = q + h * qd + half * qdd;
        trial.qd.row(k + 1) = qd + h * qdd;
      }
    }
    const Row q_next = trial.q.row(k + 1);
    for (Eigen::Index j = 0; j < n; ++j)
      if (q_next[j] < lower[j] || q_next[j] > upper[j]) outside[j] += 1.0;
  }
}

Vector vector_of(PyObject *array, const char *name, Py_ssize_t n) {
  return Array(array, name, n, -1).vector();
}

const pinocchio::Model &model_of(PyObject *value, const char *name) {
  void *model = boost::python::converter::get_lvalue_from_python(
      value, boost::python::converter::registered<pinocchio::Model>::converters);
  if (!model) throw std::invalid_argument(std::string(name) + ": expected a pinocchio.Model");
  return *static_cast<const pinocchio::Model *>(model);
}

// The raw pointer of a MuJoCo binding object (its ``_address``).
void *address_of(PyObject *engine, const char *name) {
  Owned binding(PyObject_GetAttrString(engine, name));
  Owned address(PyObject_GetAttrString(binding.get(), "_address"));
  void *pointer = PyLong_AsVoidPtr(address.get());
  if (!pointer) {
    if (!PyErr_Occurred())
      PyErr_Format(PyExc_ValueError, "mujoco: the %s is not allocated", name);
    throw PythonError();
  }
  return pointer;
}

// One trial (see the top of the file); the arrays of spec are filled in.
void run(PyObject *spec) {
  if (!PyDict_Check(spec)) throw std::invalid_argument("spec must be a dict");
  const Py_ssize_t steps = integer(item(spec, "steps"));
  const Py_ssize_t n = integer(item(spec, "n"));
  if (steps < 1 || n < 1) throw std::invalid_argument("steps and n must be >= 1");
  Trial trial(spec, steps, n);
  const Options options{number(spec, "kp"), number(spec, "kd"), number(spec, "filter_omega"),
                        flag(spec, "feedback"), flag(spec, "saturate"),
                        integer(item(spec, "delay"))};
  if (options.delay < 0) throw std::invalid_argument("delay must be >= 0");
  const Vector c_velocity = vector_of(item(spec, "coulomb_velocity"), "coulomb_velocity", n),
               p_velocity = vector_of(item(spec, "plant_coulomb_velocity"),
                                      "plant_coulomb_velocity", n);
  if (!((c_velocity.array() > 0).all() && (p_velocity.array() > 0).all()))
    throw std::invalid_argument("the Coulomb velocities must be > 0 [rad/s]");
  const pinocchio::Model &c_model = model_of(item(spec, "controller"), "controller");
  if (c_model.nq != n || c_model.nv != n)
    throw std::invalid_argument("the controller must have n joints");
  const Tanh tanh(item(spec, "tanh"));
  Controller controller(c_model, vector_of(item(spec, "c_viscous"), "c_viscous", n),
                        vector_of(item(spec, "c_coulomb"), "c_coulomb", n), c_velocity, tanh,
                        vector_of(item(spec, "coulomb_saturated"), "coulomb_saturated", n));
  std::unique_ptr<Plant> plant;
  std::unique_ptr<Mujoco> mujoco;
  PyObject *engine = item(spec, "mujoco");
  if (engine != Py_None) {  // a true_robot.MujocoPlant
    mujoco.reset(new Mujoco{static_cast<mjModel *>(address_of(engine, "model")),
                            static_cast<mjData *>(address_of(engine, "data")), {}, Vector(),
                            p_velocity});
    Owned dofs(PySequence_Fast(Owned(PyObject_GetAttrString(engine, "dofs")).get(),
                               "mujoco: dofs must be a sequence"));
    if (PySequence_Fast_GET_SIZE(dofs.get()) != n)
      throw std::invalid_argument("mujoco: expected n dofs");
    for (Py_ssize_t j = 0; j < n; ++j) {
      const long dof = integer(PySequence_Fast_GET_ITEM(dofs.get(), j));
      if (dof < 0 || dof >= mujoco->model->nv || dof >= mujoco->model->nq)
        throw std::invalid_argument("mujoco: a dof index is out of range");
      mujoco->dofs.push_back(static_cast<int>(dof));
    }
    Owned coulomb(PyObject_GetAttrString(engine, "coulomb"));
    const Vector friction = vector_of(coulomb.get(), "mujoco coulomb", n);
    if (any_nonzero(friction)) mujoco->coulomb = friction;
  } else {
    const pinocchio::Model &p_model = model_of(item(spec, "plant"), "plant");
    if (p_model.nq != n || p_model.nv != n)
      throw std::invalid_argument("the plant must have n joints");
    const Vector coulomb = vector_of(item(spec, "p_coulomb"), "p_coulomb", n);
    if ((coulomb.array() < 0).any())
      throw std::invalid_argument("Coulomb friction must be >= 0 [N m]");
    const Vector p_lead = vector_of(item(spec, "plant_coulomb_lead"), "plant_coulomb_lead", n);
    if (!((p_lead.array() >= 0).all() && p_lead.allFinite()))
      throw std::invalid_argument("the plant's Coulomb leads must be finite and >= 0 [s]");
    plant.reset(new Plant(p_model, vector_of(item(spec, "p_viscous"), "p_viscous", n),
                          coulomb, p_velocity, p_lead, tanh,
                          vector_of(item(spec, "plant_coulomb_saturated"),
                                    "plant_coulomb_saturated", n),
                          flag(spec, "plant_rk4")));
  }
  std::unique_ptr<Array> encoder_noise, q_meas, qd_meas, lag;
  if (item(spec, "encoder_noise") != Py_None) {
    encoder_noise.reset(new Array(item(spec, "encoder_noise"), "encoder_noise", steps + 1, n));
    q_meas.reset(new Array(item(spec, "q_meas"), "q_meas", steps + 1, n, true));
    qd_meas.reset(new Array(item(spec, "qd_meas"), "qd_meas", steps + 1, n, true));
  }
  if (item(spec, "lag") != Py_None) lag.reset(new Array(item(spec, "lag"), "lag", steps, -1));
  const Vector held = vector_of(item(spec, "held"), "held", n);
  std::string error;
  bool diverged = false;
  Py_BEGIN_ALLOW_THREADS
  try {
    integrate(trial, options, controller, plant.get(), mujoco.get(), encoder_noise.get(),
              q_meas.get(), qd_meas.get(), lag.get(), held, tanh, steps);
  } catch (const std::range_error &exception) {
    error = exception.what();
    diverged = true;
  } catch (const std::exception &exception) {
    error = exception.what();
  }
  Py_END_ALLOW_THREADS
  if (!error.empty()) {
    PyErr_SetString(diverged ? PyExc_FloatingPointError : PyExc_RuntimeError, error.c_str());
    throw PythonError();
  }
}

PyObject *run_trial(PyObject *, PyObject *spec) { return guarded(run, spec); }

PyMethodDef methods[] = {
    {"run", run_trial, METH_O,
     "run(spec): integrate one trial in place in the arrays of the dict spec "
     "(see simulation.simulate)."},
    {nullptr, nullptr, 0, nullptr}};

PyModuleDef module = {PyModuleDef_HEAD_INIT, "_rollout",
                      "The simulator's step loop (paramlearn_ros.core.sim.simulation).", -1,
                      methods, nullptr, nullptr, nullptr, nullptr};

}  // namespace

PyMODINIT_FUNC PyInit__rollout() { return PyModule_Create(&module); }
