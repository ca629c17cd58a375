/*
 * _pzfw: the simulator's board around the C firmware (pz_node.c), as a CPython extension.
 *
 * This file is the host's "drivers": it implements pz_hal.h with the Python simulator.
 *   can_send        -> send(frame_id, data) (a Python callable; returns whether it was sent)
 *   dac_write       -> volts[c] = code * v_per_code into an 8-double buffer (the amplifier)
 *   adc_read(1)     -> step() (the plant runs one period on those volts; returns the ADC code)
 *   adc_read(0)     -> measure() (the sensor read now; returns the ADC code)
 *   read_temps      -> temps() (returns the four raw values of NODE_TEMPS)
 *   heater_setpoint -> heater(raw centi-degrees)
 * A callback that raises stops nothing in the firmware (it gets 0 and goes on); the first
 * exception is raised from the entry point that called it, once the firmware has returned.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <structmember.h>

#include "pz_hal.h"
#include "pz_message.h"
#include "pz_node.h"

typedef struct {
    PyObject_HEAD
    pz_node node;
    PyObject *send, *step, *measure, *temps, *heater;
    Py_buffer volts;   /* 8 float64, written by dac_write */
    double v_per_code;
    PyObject *err_type, *err_value, *err_tb;
} Firmware;

static void keep_error(Firmware *f) {
    if (f->err_type == NULL) {
        PyErr_Fetch(&f->err_type, &f->err_value, &f->err_tb);
    } else {
        PyErr_Clear();
    }
}

static PyObject *done(Firmware *f) {
    if (f->err_type != NULL) {
        PyErr_Restore(f->err_type, f->err_value, f->err_tb);
        f->err_type = f->err_value = f->err_tb = NULL;
        return NULL;
    }
    Py_RETURN_NONE;
}

static long call_long(Firmware *f, PyObject *fn, PyObject *arg) {
    PyObject *r;
    long v;
    if (fn == NULL || fn == Py_None) {
        return 0;
    }
    r = arg ? PyObject_CallOneArg(fn, arg) : PyObject_CallNoArgs(fn);
    if (r == NULL) {
        keep_error(f);
        return 0;
    }
    v = PyLong_AsLong(r);
    Py_DECREF(r);
    if (v == -1 && PyErr_Occurred()) {
        keep_error(f);
        return 0;
    }
    return v;
}

int pz_hal_can_send(void *hal, uint16_t id, const uint8_t *data, uint8_t len) {
    Firmware *f = hal;
    PyObject *r;
    int ok;
    if (f->send == Py_None) {
        return 1;
    }
    {
        PyObject *args[2];
        args[0] = PyLong_FromLong((long)id);
        args[1] = PyBytes_FromStringAndSize((const char *)data, (Py_ssize_t)len);
        r = (args[0] != NULL && args[1] != NULL) ? PyObject_Vectorcall(f->send, args, 2, NULL) : NULL;
        Py_XDECREF(args[0]);
        Py_XDECREF(args[1]);
    }
    if (r == NULL) {
        keep_error(f);
        return 1;
    }
    ok = PyObject_IsTrue(r);
    Py_DECREF(r);
    if (ok < 0) {
        keep_error(f);
        return 1;
    }
    return ok ? 0 : 1;
}

void pz_hal_dac_write(void *hal, const uint16_t codes[PZ_CHANNELS]) {
    Firmware *f = hal;
    double *v = f->volts.buf;
    unsigned c;
    for (c = 0; c < PZ_CHANNELS; c++) {
        v[c] = codes[c] * f->v_per_code;
    }
}

uint32_t pz_hal_adc_read(void *hal, int sample) {
    Firmware *f = hal;
    long v = call_long(f, sample ? f->step : f->measure, NULL);
    return v < 0 ? 0u : (v > 0x3FFFF ? 0x3FFFFu : (uint32_t)v);
}

void pz_hal_read_temps(void *hal, pz_temps *out) {
    Firmware *f = hal;
    PyObject *r;
    long v[4] = {0, 0, 0, 0};
    memset(out, 0, sizeof *out);
    r = PyObject_CallNoArgs(f->temps);
    if (r == NULL || !PyArg_ParseTuple(r, "llll", &v[0], &v[1], &v[2], &v[3])) {
        Py_XDECREF(r);
        keep_error(f);
        return;
    }
    Py_DECREF(r);
    out->tc1_cc = (int32_t)v[0];
    out->tc2_cc = (int32_t)v[1];
    out->internal_cc = (int32_t)v[2];
    out->heater_pct = (int32_t)v[3];
}

void pz_hal_heater_setpoint(void *hal, int16_t setpoint_cc) {
    Firmware *f = hal;
    PyObject *arg = PyLong_FromLong(setpoint_cc);
    PyObject *r;
    if (arg == NULL) {
        keep_error(f);
        return;
    }
    r = PyObject_CallOneArg(f->heater, arg);
    Py_DECREF(arg);
    if (r == NULL) {
        keep_error(f);
        return;
    }
    Py_DECREF(r);
}

/* -- the type ---------------------------------------------------------------------- */

static int Firmware_init(Firmware *f, PyObject *args, PyObject *kw) {
    static char *names[] = {"clock", "watchdog_periods", "lockstep_timeout_cs", "status_every", "code_limit",
                            "setpoint_min_cc", "setpoint_max_cc", "v_per_code", "volts", "send", "step",
                            "measure", "temps", "heater", NULL};
    pz_config cfg;
    unsigned char clock, wd, lt;
    unsigned short every, limit;
    short smin, smax;
    double vpc;
    PyObject *volts, *send, *step, *measure, *temps, *heater;
    if (!PyArg_ParseTupleAndKeywords(args, kw, "bbbHHhhdOOOOOO", names, &clock, &wd, &lt, &every, &limit, &smin,
                                     &smax, &vpc, &volts, &send, &step, &measure, &temps, &heater)) {
        return -1;
    }
    if (f->volts.obj != NULL) {
        PyErr_SetString(PyExc_RuntimeError, "Firmware: already initialised");
        return -1;
    }
    if (PyObject_GetBuffer(volts, &f->volts, PyBUF_WRITABLE | PyBUF_C_CONTIGUOUS) < 0) {
        return -1;
    }
    if (f->volts.len != (Py_ssize_t)(PZ_CHANNELS * sizeof(double))) {
        PyBuffer_Release(&f->volts);
        PyErr_Format(PyExc_ValueError, "volts: expected a writable buffer of %d float64, got %zd bytes",
                     PZ_CHANNELS, f->volts.len);
        return -1;
    }
    if (!PyCallable_Check(step) || !PyCallable_Check(measure) || !PyCallable_Check(temps) ||
        !PyCallable_Check(heater) || (send != Py_None && !PyCallable_Check(send))) {
        PyBuffer_Release(&f->volts);
        PyErr_SetString(PyExc_TypeError, "send (or None), step, measure, temps and heater: expected callables");
        return -1;
    }
    if (wd == 0 || lt == 0 || every == 0 || clock > PZ_CLOCK_REALTIME) {
        PyBuffer_Release(&f->volts);
        PyErr_SetString(PyExc_ValueError, "clock 0|1, watchdog_periods, lockstep_timeout_cs, status_every: "
                                          "expected > 0");
        return -1;
    }
    Py_INCREF(send);
    Py_INCREF(step);
    Py_INCREF(measure);
    Py_INCREF(temps);
    Py_INCREF(heater);
    f->send = send;
    f->step = step;
    f->measure = measure;
    f->temps = temps;
    f->heater = heater;
    f->v_per_code = vpc;
    cfg.clock = clock;
    cfg.watchdog_periods = wd;
    cfg.lockstep_timeout_cs = lt;
    cfg.status_every = every;
    cfg.code_limit = limit;
    cfg.setpoint_min_cc = smin;
    cfg.setpoint_max_cc = smax;
    pz_init(&f->node, &cfg, f);
    return 0;
}

static int Firmware_traverse(Firmware *f, visitproc visit, void *arg) {
    Py_VISIT(f->send);
    Py_VISIT(f->step);
    Py_VISIT(f->measure);
    Py_VISIT(f->temps);
    Py_VISIT(f->heater);
    return 0;
}

static int Firmware_clear(Firmware *f) {
    Py_CLEAR(f->send);
    Py_CLEAR(f->step);
    Py_CLEAR(f->measure);
    Py_CLEAR(f->temps);
    Py_CLEAR(f->heater);
    return 0;
}

static void Firmware_dealloc(Firmware *f) {
    PyObject_GC_UnTrack(f);
    Firmware_clear(f);
    if (f->volts.obj != NULL) {
        PyBuffer_Release(&f->volts);
    }
    Py_XDECREF(f->err_type);
    Py_XDECREF(f->err_value);
    Py_XDECREF(f->err_tb);
    Py_TYPE(f)->tp_free((PyObject *)f);
}

static int ready(Firmware *f) {
    if (f->volts.obj == NULL) {
        PyErr_SetString(PyExc_RuntimeError, "Firmware: not initialised");
        return 0;
    }
    return 1;
}

static PyObject *Firmware_boot(Firmware *f, PyObject *unused) {
    (void)unused;
    if (!ready(f)) {
        return NULL;
    }
    pz_boot(&f->node);
    return done(f);
}

static PyObject *Firmware_tick(Firmware *f, PyObject *unused) {
    (void)unused;
    if (!ready(f)) {
        return NULL;
    }
    pz_tick(&f->node);
    return done(f);
}

/* frame(frame_id, flags, data, now_us): data is any bytes-like object */
static PyObject *Firmware_frame(Firmware *f, PyObject *const *args, Py_ssize_t nargs) {
    unsigned long long id, now;
    long flags;
    Py_buffer b;
    if (!ready(f)) {
        return NULL;
    }
    if (nargs != 4) {
        PyErr_SetString(PyExc_TypeError, "frame(frame_id, flags, data, now_us)");
        return NULL;
    }
    id = PyLong_AsUnsignedLongLong(args[0]);
    if (id == (unsigned long long)-1 && PyErr_Occurred()) {
        PyErr_Clear();   /* negative or huge: no id of the DBC */
        id = 0xFFFFFFFFull;
    }
    if (id > 0xFFFFFFFFull) {
        id = 0xFFFFFFFFull;
    }
    flags = PyLong_AsLong(args[1]);
    if (flags == -1 && PyErr_Occurred()) {
        return NULL;
    }
    now = PyLong_AsUnsignedLongLong(args[3]);
    if (now == (unsigned long long)-1 && PyErr_Occurred()) {
        return NULL;
    }
    if (PyObject_GetBuffer(args[2], &b, PyBUF_SIMPLE) < 0) {
        return NULL;
    }
    pz_on_frame(&f->node, (uint32_t)id, (uint8_t)flags, b.buf, (size_t)b.len, (uint64_t)now);
    PyBuffer_Release(&b);
    return done(f);
}

static PyObject *s_arbitration_id, *s_is_extended_id, *s_is_remote_frame, *s_is_fd, *s_is_error_frame, *s_data;

/* message(msg, wall_s): frame(msg.arbitration_id, flags of msg, msg.data, now_us) with the
 * flags and the time (whole microseconds of wall_s, 0 if negative) taken here: what
 * CNode.handle computed in Python each frame. */
static PyObject *Firmware_message(Firmware *f, PyObject *const *args, Py_ssize_t nargs) {
    PyObject *msg, *a[4] = {NULL, NULL, NULL, NULL}, *r = NULL;
    int ext, rtr, fd, err;
    double wall;
    if (nargs != 2) {
        PyErr_SetString(PyExc_TypeError, "message(msg, wall_s)");
        return NULL;
    }
    msg = args[0];
    wall = PyFloat_AsDouble(args[1]);
    if (wall == -1.0 && PyErr_Occurred()) {
        return NULL;
    }
    if ((ext = pz_message_flag(msg, s_is_extended_id)) < 0 || (rtr = pz_message_flag(msg, s_is_remote_frame)) < 0 ||
        (fd = pz_message_flag(msg, s_is_fd)) < 0 || (err = pz_message_flag(msg, s_is_error_frame)) < 0) {
        return NULL;
    }
    a[0] = PyObject_GetAttr(msg, s_arbitration_id);
    a[1] = PyLong_FromLong((ext ? 1 : 0) | (rtr ? 2 : 0) | (fd ? 4 : 0) | (err ? 8 : 0));
    a[2] = PyObject_GetAttr(msg, s_data);
    a[3] = PyLong_FromUnsignedLongLong(wall * 1e6 > 0.0 ? (unsigned long long)(wall * 1e6) : 0ull);
    if (a[0] != NULL && a[1] != NULL && a[2] != NULL && a[3] != NULL) {
        r = Firmware_frame(f, a, 4);
    }
    Py_XDECREF(a[0]);
    Py_XDECREF(a[1]);
    Py_XDECREF(a[2]);
    Py_XDECREF(a[3]);
    return r;
}

static PyObject *Firmware_poll(Firmware *f, PyObject *arg) {
    unsigned long long now = PyLong_AsUnsignedLongLong(arg);
    if (!ready(f)) {
        return NULL;
    }
    if (now == (unsigned long long)-1 && PyErr_Occurred()) {
        return NULL;
    }
    pz_poll(&f->node, (uint64_t)now);
    return done(f);
}

static PyObject *Firmware_bad(Firmware *f, void *unused) {
    const pz_bad *b = &f->node.bad;
    (void)unused;
    return Py_BuildValue("(kkkkkkk)", (unsigned long)b->unknown_id, (unsigned long)b->wrong_length,
                         (unsigned long)b->crc, (unsigned long)b->counter, (unsigned long)b->out_of_range,
                         (unsigned long)b->wrong_state, (unsigned long)b->error_frames);
}

static PyObject *Firmware_codes(Firmware *f, void *unused) {
    const uint16_t *c = f->node.codes;
    (void)unused;
    return Py_BuildValue("(HHHHHHHH)", c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]);
}

static PyObject *Firmware_last_counter(Firmware *f, void *unused) {
    (void)unused;
    if (!f->node.has_last) {
        Py_RETURN_NONE;
    }
    return PyLong_FromLong(f->node.last_counter);
}

static PyObject *Firmware_resync(Firmware *f, void *unused) {
    (void)unused;
    if (!f->node.resync_on) {
        Py_RETURN_NONE;
    }
    return Py_BuildValue("(ii)", f->node.resync_counter, f->node.resync_run);
}

static PyObject *Firmware_get_sample(Firmware *f, void *unused) {
    (void)unused;
    return PyLong_FromUnsignedLongLong(f->node.sample);
}

static int Firmware_set_sample(Firmware *f, PyObject *v, void *unused) {
    unsigned long long s;
    (void)unused;
    if (v == NULL) {
        PyErr_SetString(PyExc_TypeError, "sample cannot be deleted");
        return -1;
    }
    s = PyLong_AsUnsignedLongLong(v);
    if (s == (unsigned long long)-1 && PyErr_Occurred()) {
        return -1;
    }
    f->node.sample = s;
    return 0;
}

static PyObject *Firmware_get_slips(Firmware *f, void *unused) {
    (void)unused;
    return PyLong_FromUnsignedLong(f->node.clock_slips);
}

static int Firmware_set_slips(Firmware *f, PyObject *v, void *unused) {
    unsigned long long s;
    (void)unused;
    if (v == NULL) {
        PyErr_SetString(PyExc_TypeError, "clock_slips cannot be deleted");
        return -1;
    }
    s = PyLong_AsUnsignedLongLong(v);
    if (s == (unsigned long long)-1 && PyErr_Occurred()) {
        return -1;
    }
    f->node.clock_slips = s > 0xFFFFFFFFull ? 0xFFFFFFFFu : (uint32_t)s;
    return 0;
}

static PyGetSetDef Firmware_getset[] = {
    {"bad", (getter)Firmware_bad, NULL,
     "bad frames: (unknown_id, wrong_length, crc, counter, out_of_range, wrong_state, error_frames)", NULL},
    {"codes", (getter)Firmware_codes, NULL, "DAC codes of the held command", NULL},
    {"last_counter", (getter)Firmware_last_counter, NULL, "last applied alive counter, or None", NULL},
    {"resync", (getter)Firmware_resync, NULL, "(last refused counter, run length), or None", NULL},
    {"sample", (getter)Firmware_get_sample, (setter)Firmware_set_sample, "the node's sample number", NULL},
    {"clock_slips", (getter)Firmware_get_slips, (setter)Firmware_set_slips, "timer slips (set by the runner)",
     NULL},
    {NULL, NULL, NULL, NULL, NULL}};

#define RO(name, field, type) {name, type, offsetof(Firmware, node) + offsetof(pz_node, field), READONLY, NULL}
static PyMemberDef Firmware_members[] = {
    RO("state", state, T_UBYTE),
    RO("safe_reason", safe_reason, T_UBYTE),
    RO("watchdog_periods", watchdog_periods, T_UBYTE),
    RO("lockstep_timeout_cs", lockstep_timeout_cs, T_UBYTE),
    RO("enable", enable, T_UBYTE),
    RO("cmd_counter", cmd_counter, T_UBYTE),
    RO("cmd_fresh", cmd_fresh, T_UBYTE),
    RO("late", late, T_UBYTE),
    RO("clamped", clamped, T_UBYTE),
    RO("since_valid", since_valid, T_UINT),
    RO("run_origin", run_origin, T_ULONGLONG),
    RO("watchdog_trips", watchdog_trips, T_UINT),
    RO("late_commands", late_commands, T_UINT),
    RO("sent", sent, T_UINT),
    {NULL, 0, 0, 0, NULL}};

static PyMethodDef Firmware_methods[] = {
    {"boot", (PyCFunction)Firmware_boot, METH_NOARGS, "pz_boot"},
    {"tick", (PyCFunction)Firmware_tick, METH_NOARGS, "pz_tick: one sample period"},
    {"frame", (PyCFunction)(void (*)(void))Firmware_frame, METH_FASTCALL,
     "pz_on_frame(frame_id, flags, data, now_us)"},
    {"message", (PyCFunction)(void (*)(void))Firmware_message, METH_FASTCALL,
     "frame() of a python-can message at wall time wall_s (seconds)"},
    {"poll", (PyCFunction)Firmware_poll, METH_O, "pz_poll(now_us)"},
    {NULL, NULL, 0, NULL}};

static PyTypeObject FirmwareType = {
    PyVarObject_HEAD_INIT(NULL, 0).tp_name = "firmware_model._pzfw.Firmware",
    .tp_basicsize = sizeof(Firmware),
    .tp_flags = Py_TPFLAGS_DEFAULT | Py_TPFLAGS_HAVE_GC,
    .tp_doc = "The node's C firmware (pz_node.c) on the simulator's HAL.",
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)Firmware_init,
    .tp_dealloc = (destructor)Firmware_dealloc,
    .tp_traverse = (traverseproc)Firmware_traverse,
    .tp_clear = (inquiry)Firmware_clear,
    .tp_methods = Firmware_methods,
    .tp_members = Firmware_members,
    .tp_getset = Firmware_getset,
};

static PyObject *crc16(PyObject *self, PyObject *arg) {
    Py_buffer b;
    uint16_t c;
    (void)self;
    if (PyObject_GetBuffer(arg, &b, PyBUF_SIMPLE) < 0) {
        return NULL;
    }
    c = pz_crc16(b.buf, (size_t)b.len, 0xFFFFu);
    PyBuffer_Release(&b);
    return PyLong_FromLong(c);
}

static PyMethodDef module_methods[] = {{"crc16", crc16, METH_O, "pz_crc16(data, 0xFFFF)"}, {NULL, NULL, 0, NULL}};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_pzfw", "The node's C firmware (pz_node.c).", -1,
                                    module_methods, NULL, NULL, NULL, NULL};

PyMODINIT_FUNC PyInit__pzfw(void) {
    PyObject *m;
    if ((s_arbitration_id = PyUnicode_InternFromString("arbitration_id")) == NULL ||
        (s_is_extended_id = PyUnicode_InternFromString("is_extended_id")) == NULL ||
        (s_is_remote_frame = PyUnicode_InternFromString("is_remote_frame")) == NULL ||
        (s_is_fd = PyUnicode_InternFromString("is_fd")) == NULL ||
        (s_is_error_frame = PyUnicode_InternFromString("is_error_frame")) == NULL ||
        (s_data = PyUnicode_InternFromString("data")) == NULL) {
        return NULL;
    }
    if (PyType_Ready(&FirmwareType) < 0) {
        return NULL;
    }
    m = PyModule_Create(&module);
    if (m == NULL) {
        return NULL;
    }
    Py_INCREF(&FirmwareType);
    if (PyModule_AddObject(m, "Firmware", (PyObject *)&FirmwareType) < 0) {
        Py_DECREF(&FirmwareType);
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
