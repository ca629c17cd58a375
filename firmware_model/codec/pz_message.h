/* Reading a python-can message's fields from C: shared by the extensions that take
 * messages as they are (firmware_model/firmware/_pzfw.c, hil/records/_blfenc.c). */
#ifndef PZ_MESSAGE_H
#define PZ_MESSAGE_H

#include <Python.h>

/* msg.<name> as a truth value; -1 with the error set when the attribute is missing or
 * has no truth value */
static int pz_message_flag(PyObject *msg, PyObject *name) {
    int r;
    PyObject *v = PyObject_GetAttr(msg, name);
    if (v == NULL) {
        return -1;
    }
    r = PyObject_IsTrue(v);
    Py_DECREF(v);
    return r;
}

#endif
