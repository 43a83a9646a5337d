/* The ndarray fields the C paths read directly (common/_wirefast.c, services/arm_driver/control/_pairfast.c).
 *
 * numpy's public PyArrayObject_fields layout (ndarraytypes.h), stable across numpy 1.x and 2.x because every
 * compiled extension's PyArray_DATA/NDIM/DIMS macros read it. Neither extension builds against numpy's headers
 * (an install needs only a C compiler), so each checks this layout against a probe array in its setup() and
 * leaves the direct read off (its slower path then serves) if it ever differs.
 */
#ifndef BIACT_NDARRAY_FIELDS_H
#define BIACT_NDARRAY_FIELDS_H

#include <Python.h>

typedef struct {
    PyObject_HEAD
    char *data;
    int nd;
    Py_ssize_t *dimensions;
    Py_ssize_t *strides;
    PyObject *base;
    PyObject *descr;
    int flags;
} ArrayFields;

#define NPY_C_CONTIGUOUS 0x0001
#define NPY_ALIGNED 0x0100

#endif
