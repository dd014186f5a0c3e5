// What the simulator's two CPython extensions (_rollout.cpp, _tangent.cpp) share: the
// signal of a Python error in flight, and the items of the ``spec`` dict each is called
// with, and the call of a function of them from Python. Included after <Python.h>.
#pragma once

#include <stdexcept>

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
