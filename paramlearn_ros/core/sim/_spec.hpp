// What the simulator's two CPython extensions (_rollout.cpp, _tangent.cpp) share: the
// signal of a Python error in flight, and the items of the ``spec`` dict each is called
// with. Included after <Python.h>.
#pragma once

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

}  // namespace
