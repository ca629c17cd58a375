/* The DBC codec's compiled path (firmware_model.protocol.FastCodec): pack and unpack of one
 * message's raw integer fields, with its E2E Crc, from the plan FastCodec derives from the
 * DBC (start bit, width, signed bit and range of each field; the Crc's byte offset and the
 * data ID). Nothing here knows a message: the plan comes from the DBC at run time, as the
 * generated Python does, and the two are tested against each other on random values and
 * every frame of the fuzz corpus (tests/test_protocol.py).
 *
 * Bits are Intel (little-endian) order: bit i of the payload is bit i % 8 of byte i / 8.
 * The Crc is CRC-16/CCITT-FALSE (polynomial 0x1021, initial 0xFFFF, no reflection, no
 * final XOR) over the payload without its two Crc bytes, then the frame id as two
 * little-endian bytes; it is stored little-endian at its offset.
 *
 * Errors are the generated Python's: pack raises TypeError for a value that is not an
 * integer or for a wrong count, ValueError for one outside its field's range; unpack
 * returns None when the Crc does not match and raises ValueError for a wrong length.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <stdint.h>
#include <string.h>

#define MAX_FIELDS 64
#define MAX_LEN 64

typedef struct {
    unsigned start, width;
    uint64_t mask, sbit;
    long long lo, hi;
} field;

typedef struct {
    PyObject_HEAD
    Py_ssize_t length;
    Py_ssize_t nfields;
    Py_ssize_t crc_offset; /* -1: no Crc */
    uint8_t data_id[2];
    field f[MAX_FIELDS];
} Codec;

static uint16_t crc_table[256];

static void crc_init(void) {
    unsigned i, b;
    for (i = 0; i < 256; i++) {
        uint16_t c = (uint16_t)(i << 8);
        for (b = 0; b < 8; b++) {
            c = (uint16_t)((c & 0x8000u) ? ((unsigned)c << 1) ^ 0x1021u : (unsigned)c << 1);
        }
        crc_table[i] = c;
    }
}

static uint16_t crc16(const uint8_t *d, Py_ssize_t n, uint16_t c) {
    Py_ssize_t i;
    for (i = 0; i < n; i++) {
        c = (uint16_t)((c << 8) ^ crc_table[((c >> 8) ^ d[i]) & 0xFFu]);
    }
    return c;
}

static uint16_t e2e(const Codec *s, const uint8_t *d) {
    Py_ssize_t o = s->crc_offset;
    uint16_t c = crc16(d, o, 0xFFFFu);
    c = crc16(d + o + 2, s->length - o - 2, c);
    return crc16(s->data_id, 2, c);
}

static int Codec_init(Codec *self, PyObject *args, PyObject *kw) {
    static char *names[] = {"length", "fields", "crc_offset", "frame_id", NULL};
    Py_ssize_t length, crc_offset, i;
    unsigned long frame_id;
    PyObject *fields, *seq;
    if (!PyArg_ParseTupleAndKeywords(args, kw, "nOnk", names, &length, &fields, &crc_offset, &frame_id)) {
        return -1;
    }
    if (length < 1 || length > MAX_LEN) {
        PyErr_Format(PyExc_ValueError, "length: expected 1..%d bytes, got %zd", MAX_LEN, length);
        return -1;
    }
    if (crc_offset >= 0 && crc_offset + 2 > length) {
        PyErr_SetString(PyExc_ValueError, "crc_offset: the Crc's two bytes must lie inside the payload");
        return -1;
    }
    seq = PySequence_Fast(fields, "fields: expected a sequence of (start, width, signed bit, lo, hi)");
    if (seq == NULL) {
        return -1;
    }
    if (PySequence_Fast_GET_SIZE(seq) > MAX_FIELDS) {
        Py_DECREF(seq);
        PyErr_Format(PyExc_ValueError, "fields: at most %d", MAX_FIELDS);
        return -1;
    }
    self->nfields = PySequence_Fast_GET_SIZE(seq);
    for (i = 0; i < self->nfields; i++) {
        field *f = &self->f[i];
        unsigned long long sbit;
        if (!PyArg_ParseTuple(PySequence_Fast_GET_ITEM(seq, i), "IIKLL;fields: expected (start, width, signed bit, "
                              "lo, hi) of integers", &f->start, &f->width, &sbit, &f->lo, &f->hi)) {
            Py_DECREF(seq);
            return -1;
        }
        if (f->width < 1 || f->width > 63 || f->start + f->width > 8u * (unsigned)length) {
            Py_DECREF(seq);
            PyErr_Format(PyExc_ValueError, "fields[%zd]: expected 1..63 bits inside the payload", i);
            return -1;
        }
        f->mask = (1ull << f->width) - 1u;
        f->sbit = sbit;
    }
    Py_DECREF(seq);
    self->length = length;
    self->crc_offset = crc_offset;
    self->data_id[0] = (uint8_t)(frame_id & 0xFFu);
    self->data_id[1] = (uint8_t)((frame_id >> 8) & 0xFFu);
    return 0;
}

/* One field's raw value into the payload (range-checked by the caller). */
static void put(const field *f, long long v, uint8_t *d) {
    uint64_t x = (uint64_t)v & f->mask;
    unsigned bit = f->start, left = f->width;
    while (left) {
        unsigned off = bit & 7u, n = 8u - off;
        if (n > left) {
            n = left;
        }
        d[bit >> 3] |= (uint8_t)((x & ((1u << n) - 1u)) << off);
        x >>= n;
        bit += n;
        left -= n;
    }
}

static int put_checked(const field *f, long long v, uint8_t *d) {
    if (v < f->lo || v > f->hi) {
        PyErr_SetString(PyExc_ValueError, "a raw value is outside its signal range");
        return -1;
    }
    put(f, v, d);
    return 0;
}

static int put_object(const field *f, PyObject *o, uint8_t *d) {
    int overflow = 0;
    long long v;
    if (!PyLong_Check(o)) {
        PyErr_Format(PyExc_TypeError, "a raw value must be an integer, got %.80s", Py_TYPE(o)->tp_name);
        return -1;
    }
    v = PyLong_AsLongLongAndOverflow(o, &overflow);
    if (overflow) {
        PyErr_SetString(PyExc_ValueError, "a raw value is outside its signal range");
        return -1;
    }
    return put_checked(f, v, d);
}

static PyObject *finish(Codec *self, uint8_t *d) {
    if (self->crc_offset >= 0) {
        uint16_t c = e2e(self, d);
        d[self->crc_offset] = (uint8_t)(c & 0xFFu);
        d[self->crc_offset + 1] = (uint8_t)(c >> 8);
    }
    return PyBytes_FromStringAndSize((const char *)d, self->length);
}

static PyObject *Codec_pack(Codec *self, PyObject *const *args, Py_ssize_t nargs) {
    uint8_t d[MAX_LEN];
    Py_ssize_t i;
    if (nargs != self->nfields) {
        PyErr_Format(PyExc_TypeError, "expected %zd values, got %zd", self->nfields, nargs);
        return NULL;
    }
    memset(d, 0, sizeof d);
    for (i = 0; i < nargs; i++) {
        if (put_object(&self->f[i], args[i], d) < 0) {
            return NULL;
        }
    }
    return finish(self, d);
}

static int float_arg(PyObject *o, const char *name, double *out) {
    *out = PyFloat_AsDouble(o);
    if (*out == -1.0 && PyErr_Occurred()) {
        PyErr_Format(PyExc_TypeError, "pack_scaled: %s: expected a number, got %.80s", name, Py_TYPE(o)->tp_name);
        return -1;
    }
    return 0;
}

static int float_buffer(PyObject *o, Py_buffer *b, int flags, const char *name) {
    if (PyObject_GetBuffer(o, b, flags | PyBUF_FORMAT | PyBUF_C_CONTIGUOUS) < 0) {
        return -1;
    }
    if (b->itemsize != 8 || b->format == NULL || strcmp(b->format, "d") != 0) {
        PyBuffer_Release(b);
        PyErr_Format(PyExc_TypeError, "pack_scaled: %s: expected C-contiguous float64 values", name);
        return -1;
    }
    return 0;
}

/* pack_scaled(h_1, ..., h_m, u, row, scale, limit, volts, k): the payload of the first m
 * fields h_i (raw integers, as pack takes them) and, in the last n = nfields - m, the DAC
 * codes of the channel volts row[i] * u. Those volts are written to volts[k] (volts: a
 * C-contiguous float64 array of shape (N, n); the run's record), then each is clamped to
 * at most limit and converted as (long long)(v * scale + 0.5) if v > 0, else 0 (NaN: 0):
 * hil.run.dac.command_codes' arithmetic, in the same order, so the same codes (tested
 * equal over random volts, NaN and out-of-range ones). The bench's BENCH_CMD of a period
 * in one call: the compiled conversion and this pack cost 0.7 µs as two calls. */
static PyObject *Codec_pack_scaled(Codec *self, PyObject *const *args, Py_ssize_t nargs) {
    uint8_t d[MAX_LEN];
    Py_ssize_t m = nargs - 6, n, i, k;
    double u, scale, limit;
    double *row, *out;
    Py_buffer rb, vb;
    PyObject *res = NULL;
    if (m < 0 || m > self->nfields) {
        PyErr_Format(PyExc_TypeError, "pack_scaled: expected the head fields, then u, row, scale, limit, volts, k; "
                     "got %zd arguments", nargs);
        return NULL;
    }
    n = self->nfields - m;
    if (float_arg(args[m], "u", &u) < 0 || float_arg(args[m + 2], "scale", &scale) < 0 ||
        float_arg(args[m + 3], "limit", &limit) < 0) {
        return NULL;
    }
    k = PyLong_AsSsize_t(args[m + 5]);
    if (k == -1 && PyErr_Occurred()) {
        return NULL;
    }
    if (float_buffer(args[m + 1], &rb, PyBUF_SIMPLE, "row") < 0) {
        return NULL;
    }
    if (float_buffer(args[m + 4], &vb, PyBUF_WRITABLE | PyBUF_ND, "volts") < 0) {
        PyBuffer_Release(&rb);
        return NULL;
    }
    if (rb.len != n * 8 || vb.ndim != 2 || vb.shape[1] != n || k < 0 || k >= vb.shape[0]) {
        PyErr_Format(PyExc_ValueError, "pack_scaled: expected a row of %zd channels and volts of shape (N, %zd) "
                     "with 0 <= k < N", n, n);
        goto done;
    }
    memset(d, 0, sizeof d);
    for (i = 0; i < m; i++) {
        if (put_object(&self->f[i], args[i], d) < 0) {
            goto done;
        }
    }
    row = (double *)rb.buf;
    out = (double *)vb.buf + k * n;
    for (i = 0; i < n; i++) {
        double v = row[i] * u;
        long long c = 0;
        out[i] = v;
        if (v > limit) {
            v = limit;
        }
        if (v > 0.0) {
            c = (long long)(v * scale + 0.5);
        }
        if (put_checked(&self->f[m + i], c, d) < 0) {
            goto done;
        }
    }
    res = finish(self, d);
done:
    PyBuffer_Release(&rb);
    PyBuffer_Release(&vb);
    return res;
}

static PyObject *Codec_unpack(Codec *self, PyObject *data) {
    Py_buffer b;
    const uint8_t *d;
    PyObject *out;
    Py_ssize_t i;
    if (PyObject_GetBuffer(data, &b, PyBUF_SIMPLE) < 0) {
        return NULL;
    }
    if (b.len != self->length) {
        PyBuffer_Release(&b);
        PyErr_Format(PyExc_ValueError, "expected %zd data bytes, got %zd", self->length, b.len);
        return NULL;
    }
    d = (const uint8_t *)b.buf;
    if (self->crc_offset >= 0 &&
        e2e(self, d) != (uint16_t)(d[self->crc_offset] | (d[self->crc_offset + 1] << 8))) {
        PyBuffer_Release(&b);
        Py_RETURN_NONE;
    }
    out = PyTuple_New(self->nfields);
    if (out == NULL) {
        PyBuffer_Release(&b);
        return NULL;
    }
    for (i = 0; i < self->nfields; i++) {
        const field *f = &self->f[i];
        uint64_t x = 0;
        unsigned bit = f->start, got = 0;
        PyObject *v;
        while (got < f->width) {
            unsigned off = bit & 7u, n = 8u - off;
            if (n > f->width - got) {
                n = f->width - got;
            }
            x |= (uint64_t)((d[bit >> 3] >> off) & ((1u << n) - 1u)) << got;
            bit += n;
            got += n;
        }
        if (f->sbit && (x & f->sbit)) {
            v = PyLong_FromLongLong((long long)x - (long long)(f->sbit << 1));
        } else {
            v = PyLong_FromUnsignedLongLong(x);
        }
        if (v == NULL) {
            Py_DECREF(out);
            PyBuffer_Release(&b);
            return NULL;
        }
        PyTuple_SET_ITEM(out, i, v);
    }
    PyBuffer_Release(&b);
    return out;
}

static PyMethodDef Codec_methods[] = {
    {"pack", (PyCFunction)(void (*)(void))Codec_pack, METH_FASTCALL, "raw field values -> payload bytes (Crc set)"},
    {"pack_scaled", (PyCFunction)(void (*)(void))Codec_pack_scaled, METH_FASTCALL,
     "head raw values, u, row, scale, limit, volts, k -> payload with the last fields the codes of row * u"},
    {"unpack", (PyCFunction)Codec_unpack, METH_O, "payload -> tuple of raw field values, or None (Crc mismatch)"},
    {NULL, NULL, 0, NULL}};

static PyTypeObject CodecType = {
    PyVarObject_HEAD_INIT(NULL, 0).tp_name = "firmware_model._pzcodec.Codec",
    .tp_basicsize = sizeof(Codec),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "Codec(length, fields, crc_offset, frame_id): one DBC message's raw fields (FastCodec's plan).",
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)Codec_init,
    .tp_methods = Codec_methods,
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_pzcodec", "The DBC codec's compiled path.", -1,
                                    NULL, NULL, NULL, NULL, NULL};

PyMODINIT_FUNC PyInit__pzcodec(void) {
    PyObject *m;
    crc_init();
    if (PyType_Ready(&CodecType) < 0) {
        return NULL;
    }
    m = PyModule_Create(&module);
    if (m == NULL) {
        return NULL;
    }
    Py_INCREF(&CodecType);
    if (PyModule_AddObject(m, "Codec", (PyObject *)&CodecType) < 0) {
        Py_DECREF(&CodecType);
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
