/* Shared helpers of the compiled kernels (rigid-body step, control cascade).

   The kernels evaluate exactly the floating-point operations of their Python twins, in the same order, so a
   trajectory is bit-identical whichever one runs: build with -ffp-contract=off (no fused multiply-add) on an
   SSE2 target, call the same libm functions CPython's math module calls, and spell Python's two-argument
   min/max and float modulo as Python defines them (NaN and signed-zero behaviour included). */
#ifndef SITL_PEG_NATIVE_FLOAT_H
#define SITL_PEG_NATIVE_FLOAT_H

#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>

/* Python's min(a, b): a unless b < a. */
static inline double py_min(double a, double b) { return (b < a) ? b : a; }
/* Python's max(a, b): a unless b > a. */
static inline double py_max(double a, double b) { return (b > a) ? b : a; }

/* Python's float a % b (the result takes the sign of b). */
static inline double py_mod(double a, double b) {
    double r = fmod(a, b);
    if (r != 0.0) {
        if ((b < 0.0) != (r < 0.0)) r += b;
    } else {
        r = copysign(0.0, b);
    }
    return r;
}

/* math.hypot itself: CPython's two-argument hypot is correctly rounded and the C library's is not always, so
   the kernels call it to stay bit-identical (the cascade once or twice a step, the physics only on the ground). */
static PyObject *py_hypot_fn = NULL;

static inline int import_py_hypot(void) {
    if (py_hypot_fn != NULL) return 0;
    PyObject *math = PyImport_ImportModule("math");
    if (math == NULL) return -1;
    py_hypot_fn = PyObject_GetAttrString(math, "hypot");
    Py_DECREF(math);
    return py_hypot_fn == NULL ? -1 : 0;
}

/* math.hypot(x, y); -1.0 with a Python error set on failure. */
static inline double py_hypot(double x, double y) {
    PyObject *a[2] = {PyFloat_FromDouble(x), PyFloat_FromDouble(y)};
    double h = -1.0;
    if (a[0] != NULL && a[1] != NULL) {
        PyObject *r = PyObject_Vectorcall(py_hypot_fn, a, 2, NULL);
        if (r != NULL) {
            h = PyFloat_AS_DOUBLE(r);
            Py_DECREF(r);
        }
    }
    Py_XDECREF(a[0]);
    Py_XDECREF(a[1]);
    return h;
}

/* n doubles from a tuple or list of numbers into out; 0 on success, -1 with a Python error set. */
static inline int read_doubles(PyObject *seq, Py_ssize_t n, double *out, const char *name) {
    PyObject **items;
    Py_ssize_t len;
    if (PyTuple_Check(seq)) {
        len = PyTuple_GET_SIZE(seq);
        items = &PyTuple_GET_ITEM(seq, 0);
    } else if (PyList_Check(seq)) {
        len = PyList_GET_SIZE(seq);
        items = PyList_GET_SIZE(seq) ? &PyList_GET_ITEM(seq, 0) : NULL;
    } else {
        PyErr_Format(PyExc_TypeError, "%s must be a tuple or list of %zd numbers", name, n);
        return -1;
    }
    if (len != n) {
        PyErr_Format(PyExc_ValueError, "%s must hold %zd numbers, got %zd", name, n, len);
        return -1;
    }
    for (Py_ssize_t i = 0; i < n; i++) {
        PyObject *x = items[i];
        out[i] = PyFloat_CheckExact(x) ? PyFloat_AS_DOUBLE(x) : PyFloat_AsDouble(x);
        if (out[i] == -1.0 && PyErr_Occurred()) return -1;
    }
    return 0;
}

/* A new tuple (as_list 0) or list (as_list 1) of n floats, or NULL with a Python error set. */
static inline PyObject *floats_of(const double *x, Py_ssize_t n, int as_list) {
    PyObject *t = as_list ? PyList_New(n) : PyTuple_New(n);
    if (t == NULL) return NULL;
    for (Py_ssize_t i = 0; i < n; i++) {
        PyObject *f = PyFloat_FromDouble(x[i]);
        if (f == NULL) {
            Py_DECREF(t);
            return NULL;
        }
        if (as_list)
            PyList_SET_ITEM(t, i, f);
        else
            PyTuple_SET_ITEM(t, i, f);
    }
    return t;
}

static inline PyObject *tuple_of(const double *x, Py_ssize_t n) { return floats_of(x, n, 0); }
static inline PyObject *list_of(const double *x, Py_ssize_t n) { return floats_of(x, n, 1); }

/* A tuple of the n new references in items (each may be NULL after a failed allocation: then every one is
   released and NULL returned with the Python error set). */
static inline PyObject *tuple_taking(PyObject **items, Py_ssize_t n) {
    PyObject *t = NULL;
    for (Py_ssize_t i = 0; i < n; i++)
        if (items[i] == NULL) goto fail;
    t = PyTuple_New(n);
    if (t == NULL) goto fail;
    for (Py_ssize_t i = 0; i < n; i++) PyTuple_SET_ITEM(t, i, items[i]);
    return t;
fail:
    for (Py_ssize_t i = 0; i < n; i++) Py_XDECREF(items[i]);
    return NULL;
}

/* Overwrite the n items of a list of floats in place; 0 on success, -1 with a Python error set. */
static inline int store_doubles(PyObject *list, const double *x, Py_ssize_t n, const char *name) {
    if (!PyList_Check(list) || PyList_GET_SIZE(list) != n) {
        PyErr_Format(PyExc_TypeError, "%s must be a list of %zd floats", name, n);
        return -1;
    }
    for (Py_ssize_t i = 0; i < n; i++) {
        PyObject *f = PyFloat_FromDouble(x[i]);
        if (f == NULL) return -1;
        PyObject *old = PyList_GET_ITEM(list, i);
        PyList_SET_ITEM(list, i, f);
        Py_XDECREF(old);
    }
    return 0;
}

/* ---- quaternions (Hamilton, w x y z, body -> NED), as sitl_peg.physics.floatmath -------------------------- */
static inline void q_normalize(const double *q, double *out) {
    double n = sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]);
    if (!(n > 1e-12 && n < INFINITY)) {
        out[0] = 1.0;
        out[1] = out[2] = out[3] = 0.0;
        return;
    }
    double a = q[0] / n, b = q[1] / n, c = q[2] / n, d = q[3] / n;
    out[0] = a;
    out[1] = b;
    out[2] = c;
    out[3] = d;
}

static inline double yaw_of(const double *q) {
    double w = q[0], x = q[1], y = q[2], z = q[3];
    return atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z));
}

#endif
