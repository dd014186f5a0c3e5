// What the core's CPython extensions (_rollout.cpp, _tangent.cpp, _posterior.cpp) share:
// the signal of a Python error in flight, the items of the ``spec`` dict each is called
// with (a float, an integer, a float64 array), and the call of a function of them from
// Python. Included after <Python.h>.
#pragma once

#include <stdexcept>
#include <string>
#include <vector>

namespace {

// A Python error is set: return NULL to the interpreter.
struct PythonError {};

// The item ``key`` of the dict ``spec`` (borrowed); KeyError if it is missing.
PyObject *item(PyObject *spec, const char *key) {
  PyObject *value = PyDict_GetItemString(spec, key);
  if (!value) {
    PyErr_Format(PyExc_KeyError, "spec lacks %s", key);
    throw PythonError();
  }
  return value;
}

// The float ``spec[key]``.
double number(PyObject *spec, const char *key) {
  const double value = PyFloat_AsDouble(item(spec, key));
  if (value == -1.0 && PyErr_Occurred()) throw PythonError();
  return value;
}

// The integer ``spec[key]``.
inline long integer(PyObject *spec, const char *key) {
  const long result = PyLong_AsLong(item(spec, key));
  if (result == -1 && PyErr_Occurred()) throw PythonError();
  return result;
}

// The C-contiguous float64 array (numpy) ``spec[key]`` of a given shape, held for the call.
class Float64Buffer {
 public:
  Float64Buffer(PyObject *spec, const char *key, std::vector<Py_ssize_t> shape,
                bool writable = false)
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
  ~Float64Buffer() { PyBuffer_Release(&view_); }
  Float64Buffer(const Float64Buffer &) = delete;
  Float64Buffer &operator=(const Float64Buffer &) = delete;

  double *data() const { return static_cast<double *>(view_.buf); }
  double operator[](Py_ssize_t k) const { return data()[k]; }

 protected:
  Py_buffer view_;
  std::vector<Py_ssize_t> shape_;
};

// A call of ``body(spec)`` with its C++ exceptions as Python ones.
template <typename Body>
PyObject *guarded(Body body, PyObject *spec) {
  try {
    body(spec);
  } catch (const PythonError &) {
    return nullptr;
  } catch (const std::invalid_argument &exception) {
    PyErr_SetString(PyExc_ValueError, exception.what());
    return nullptr;
  } catch (const std::exception &exception) {
    PyErr_SetString(PyExc_RuntimeError, exception.what());
    return nullptr;
  }
  Py_RETURN_NONE;
}

}  // namespace
