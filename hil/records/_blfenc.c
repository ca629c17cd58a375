/* The bus log's compiled path (hil.records.blf.FastBLFWriter.write): a batch of python-can
 * messages -> the BLF objects FastBLFWriter's struct formats give, byte for byte, and the
 * frames counted by direction and shape into the bus log's table (hil.records.buslog).
 * The Python loop stays the fallback; tests/test_blf.py checks the two give the same bytes
 * and counts.
 *
 *   encode(msgs, start, channel, counts) -> bytes
 *
 * start: the file's time origin (seconds); each object's time is (timestamp - start) in
 * whole nanoseconds, 0 if negative. counts: a writable buffer of SHAPES int64 counters,
 * index shape_index(is_rx, n_bytes, is_fd, brs, extended) (hil/records/blf.py has the
 * same formula), or None. A frame's data beyond 64 bytes (more than any CAN FD frame carries)
 * is neither logged nor counted.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <stdint.h>
#include <string.h>

#include "pz_message.h"

#define CAN_MESSAGE 1
#define CAN_ERROR_EXT 73
#define CAN_FD_MESSAGE 100
#define TIME_ONE_NANS 2
#define EXT_ID 0x80000000u
#define REMOTE 0x80u
#define DIR 0x1u
#define EDL 0x1u
#define BRS 0x2u
#define ESI 0x4u
#define HEAD 32
#define FD_SIZE (HEAD + 20 + 64)
#define CAN_SIZE (HEAD + 16)
#define ERR_SIZE (HEAD + 32)
#define SHAPES (2 * 65 * 8)

static PyObject *s_timestamp, *s_arbitration_id, *s_is_extended_id, *s_is_remote_frame, *s_is_rx, *s_data,
    *s_is_error_frame, *s_is_fd, *s_bitrate_switch, *s_error_state_indicator, *s_dlc;

static uint8_t fd_dlc(long n) {
    static const uint8_t len[16] = {0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64};
    uint8_t i;
    if (n <= 8) {
        return (uint8_t)(n < 0 ? 0 : n);
    }
    for (i = 9; i < 16; i++) {
        if (len[i] >= n) {
            return i;
        }
    }
    return 15;
}

static void put16(uint8_t *p, unsigned v) {
    p[0] = (uint8_t)(v & 0xFFu);
    p[1] = (uint8_t)((v >> 8) & 0xFFu);
}

static void put32(uint8_t *p, uint32_t v) {
    put16(p, v & 0xFFFFu);
    put16(p + 2, v >> 16);
}

static void put64(uint8_t *p, uint64_t v) {
    put32(p, (uint32_t)(v & 0xFFFFFFFFu));
    put32(p + 4, (uint32_t)(v >> 32));
}

/* "LOBJ", header size, header version 1, object size, type; V1: flags, client, version, time */
static void header(uint8_t *p, unsigned size, unsigned type, uint64_t tns) {
    memcpy(p, "LOBJ", 4);
    put16(p + 4, HEAD);
    put16(p + 6, 1);
    put32(p + 8, size);
    put32(p + 12, type);
    put32(p + 16, TIME_ONE_NANS);
    put16(p + 20, 0);
    put16(p + 22, 0);
    put64(p + 24, tns);
}

static int integer(PyObject *msg, PyObject *name, long long *out) {
    PyObject *v = PyObject_GetAttr(msg, name);
    if (v == NULL) {
        return -1;
    }
    *out = PyLong_AsLongLong(v);
    Py_DECREF(v);
    return (*out == -1 && PyErr_Occurred()) ? -1 : 0;
}

static PyObject *encode(PyObject *self, PyObject *args) {
    PyObject *msgs, *seq, *counts_obj, *out = NULL;
    double start;
    unsigned channel;
    Py_buffer counts = {0};
    int64_t *cnt = NULL;
    Py_ssize_t n, i, size = 0;
    uint8_t *p;
    (void)self;
    if (!PyArg_ParseTuple(args, "OdIO", &msgs, &start, &channel, &counts_obj)) {
        return NULL;
    }
    if (counts_obj != Py_None) {
        if (PyObject_GetBuffer(counts_obj, &counts, PyBUF_WRITABLE | PyBUF_FORMAT) < 0) {
            return NULL;
        }
        if (counts.len != (Py_ssize_t)(SHAPES * sizeof(int64_t)) || counts.itemsize != 8) {
            PyBuffer_Release(&counts);
            PyErr_Format(PyExc_ValueError, "counts: expected a writable buffer of %d int64", SHAPES);
            return NULL;
        }
        cnt = (int64_t *)counts.buf;
    }
    seq = PySequence_Fast(msgs, "msgs: expected a sequence of can.Message");
    if (seq == NULL) {
        goto done;
    }
    n = PySequence_Fast_GET_SIZE(seq);
    out = PyBytes_FromStringAndSize(NULL, n * FD_SIZE); /* the largest object; shrunk at the end */
    if (out == NULL) {
        goto done;
    }
    p = (uint8_t *)PyBytes_AS_STRING(out);
    for (i = 0; i < n; i++) {
        PyObject *msg = PySequence_Fast_GET_ITEM(seq, i), *ts_obj, *data_obj;
        Py_buffer data;
        double ts, dt;
        uint64_t tns;
        long long arb_ll, dlc;
        uint32_t arb;
        int ext, rtr, rx, err, fd, brs, esi;
        unsigned flags;
        Py_ssize_t len;
        uint8_t *o = p + size;
        ts_obj = PyObject_GetAttr(msg, s_timestamp);
        if (ts_obj == NULL) {
            goto fail;
        }
        ts = PyFloat_AsDouble(ts_obj);
        Py_DECREF(ts_obj);
        if (ts == -1.0 && PyErr_Occurred()) {
            goto fail;
        }
        dt = (ts - start) * 1e9;
        tns = dt > 0.0 ? (uint64_t)dt : 0u;
        if (integer(msg, s_arbitration_id, &arb_ll) < 0 || integer(msg, s_dlc, &dlc) < 0) {
            goto fail;
        }
        if (arb_ll < 0 || arb_ll > 0x7FFFFFFFLL) {
            PyErr_Format(PyExc_ValueError, "arbitration_id: expected 0..0x7FFFFFFF, got %lld", arb_ll);
            goto fail;
        }
        if ((ext = pz_message_flag(msg, s_is_extended_id)) < 0 || (rtr = pz_message_flag(msg, s_is_remote_frame)) < 0 ||
            (rx = pz_message_flag(msg, s_is_rx)) < 0 || (err = pz_message_flag(msg, s_is_error_frame)) < 0 ||
            (fd = pz_message_flag(msg, s_is_fd)) < 0 || (brs = pz_message_flag(msg, s_bitrate_switch)) < 0 ||
            (esi = pz_message_flag(msg, s_error_state_indicator)) < 0) {
            goto fail;
        }
        arb = (uint32_t)arb_ll | (ext ? EXT_ID : 0u);
        flags = (rtr ? REMOTE : 0u) | (rx ? 0u : DIR);
        data_obj = PyObject_GetAttr(msg, s_data);
        if (data_obj == NULL) {
            goto fail;
        }
        if (PyObject_GetBuffer(data_obj, &data, PyBUF_SIMPLE) < 0) {
            Py_DECREF(data_obj);
            goto fail;
        }
        len = data.len > 64 ? 64 : data.len;
        if (err) {
            memset(o, 0, ERR_SIZE);
            header(o, ERR_SIZE, CAN_ERROR_EXT, tns);
            put16(o + HEAD, channel);
            o[HEAD + 10] = fd_dlc(dlc > 64 ? 64 : (long)dlc);
            put32(o + HEAD + 16, arb);
            memcpy(o + HEAD + 24, data.buf, len > 8 ? 8 : (size_t)len);
            size += ERR_SIZE;
        } else if (fd) {
            memset(o, 0, FD_SIZE);
            header(o, FD_SIZE, CAN_FD_MESSAGE, tns);
            put16(o + HEAD, channel);
            o[HEAD + 2] = (uint8_t)flags;
            o[HEAD + 3] = fd_dlc(dlc > 64 ? 64 : (long)dlc);
            put32(o + HEAD + 4, arb);
            o[HEAD + 13] = (uint8_t)(EDL | (brs ? BRS : 0u) | (esi ? ESI : 0u));
            o[HEAD + 14] = (uint8_t)len;
            memcpy(o + HEAD + 20, data.buf, (size_t)len);
            size += FD_SIZE;
        } else {
            if (dlc < 0 || dlc > 255) {
                PyBuffer_Release(&data);
                Py_DECREF(data_obj);
                PyErr_Format(PyExc_ValueError, "dlc: expected 0..255, got %lld", dlc);
                goto fail;
            }
            memset(o, 0, CAN_SIZE);
            header(o, CAN_SIZE, CAN_MESSAGE, tns);
            put16(o + HEAD, channel);
            o[HEAD + 2] = (uint8_t)flags;
            o[HEAD + 3] = (uint8_t)dlc;
            put32(o + HEAD + 4, arb);
            memcpy(o + HEAD + 8, data.buf, len > 8 ? 8 : (size_t)len);
            size += CAN_SIZE;
        }
        PyBuffer_Release(&data);
        Py_DECREF(data_obj);
        if (cnt != NULL) {
            cnt[(((rx ? 65 : 0) + len) * 2 + (fd ? 1 : 0)) * 4 + (brs ? 2 : 0) + (ext ? 1 : 0)] += 1;
        }
    }
    if (_PyBytes_Resize(&out, size) < 0) {
        out = NULL;
    }
    goto done;
fail:
    Py_CLEAR(out);
done:
    Py_XDECREF(seq);
    if (cnt != NULL) {
        PyBuffer_Release(&counts);
    }
    return out;
}

static PyMethodDef methods[] = {
    {"encode", encode, METH_VARARGS, "encode(msgs, start, channel, counts) -> the frames' BLF objects"},
    {NULL, NULL, 0, NULL}};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_blfenc", "The bus log's compiled path.", -1, methods,
                                    NULL, NULL, NULL, NULL};

PyMODINIT_FUNC PyInit__blfenc(void) {
#define INTERN(v, s)                                                                                                  \
    if ((v = PyUnicode_InternFromString(s)) == NULL) {                                                                \
        return NULL;                                                                                                  \
    }
    INTERN(s_timestamp, "timestamp")
    INTERN(s_arbitration_id, "arbitration_id")
    INTERN(s_is_extended_id, "is_extended_id")
    INTERN(s_is_remote_frame, "is_remote_frame")
    INTERN(s_is_rx, "is_rx")
    INTERN(s_data, "data")
    INTERN(s_is_error_frame, "is_error_frame")
    INTERN(s_is_fd, "is_fd")
    INTERN(s_bitrate_switch, "bitrate_switch")
    INTERN(s_error_state_indicator, "error_state_indicator")
    INTERN(s_dlc, "dlc")
#undef INTERN
    return PyModule_Create(&module);
}
