/* common._wirefast: the state-block fixed wire layouts (common/messages/state_fast.py), one C call each way.
 *
 * Why C: a 100 Hz service wakes with cold caches, and on a shared CPU every Python step and every C call after
 * a wake-up is a cache miss. The pure-Python fixed-layout path makes several of them per block each way; this
 * makes one (`biact bench codec` prints both, side by side). It implements exactly the same rules, and
 * state_fast.py keeps the Python path as the reference and the fallback (tests check both agree on every byte
 * change of a block). Anything this does not recognise returns None, never raises for bad input: the caller
 * then takes the Python path, which accepts or names the bad field.
 *
 * The layouts are made in Python (state_fast.layout) and handed over as plain objects:
 *   encode index: {(rig, arm, mode, n, *joints): (template bytes, int32 blob)}
 *       blob = [size, n, j, off_seq, off_t_ns, off_first_tick, off_dt_ns, data_off * 10]
 *   decode index: {size: [(constant stretches back to back, int32 blob, key, leader side, follower side)]}
 *       blob = [off_seq, off_t_ns, off_first_tick, off_dt_ns, n_spans, (start, length) * n_spans]
 * The offsets point at the 8 value bytes after each int's msgpack marker (uint64 for seq and first_tick,
 * int64 for t_ns and dt_ns); the spans are every byte that is not an int value or bin data.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <structmember.h>
#include <stdint.h>
#include <string.h>

#include "_ndarray_fields.h" /* the encoder reads its arrays directly */

#define N_ARRAYS 10
#define ENC_HDR 7

static PyObject *g_enc_index, *g_dec_index, *g_block_type, *g_plain_signals, *g_wire_signals, *g_ndarray;
static PyObject *s_seq, *s_t_ns, *s_first_tick, *s_dt_ns, *s_rig, *s_arm, *s_mode, *s_n, *s_joints, *s_faults;
static PyObject *s_leader, *s_follower, *s_buf, *s_side;
static PyObject *s_sig[5];


static PyObject *g_f8, *g_fallback, *g_encode_fallback;
static int g_arrays_ok;
static Py_ssize_t g_sig_off[5];
/* JointStateBlock's fields, in slot-offset order of g_block_off (rig..n is also the start of a layout key) */
enum { F_SEQ, F_T_NS, F_FIRST_TICK, F_DT_NS, F_RIG, F_ARM, F_MODE, F_N, F_JOINTS, F_FAULTS, F_LEADER, F_FOLLOWER,
       N_BLOCK_FIELDS };
static Py_ssize_t g_block_off[N_BLOCK_FIELDS], g_buf_off, g_side_off;
#define SLOT(obj, off) (*(PyObject **)((char *)(obj) + (off)))

static uint64_t rd_be64(const unsigned char *p) {
    uint64_t v = 0;
    for (int i = 0; i < 8; i++) v = (v << 8) | p[i];
    return v;
}

static void wr_be64(unsigned char *p, uint64_t v) {
    for (int i = 7; i >= 0; i--) {
        p[i] = (unsigned char)(v & 0xff);
        v >>= 8;
    }
}

static int32_t blob_at(PyObject *blob, Py_ssize_t i) {
    int32_t v;
    memcpy(&v, PyBytes_AS_STRING(blob) + 4 * i, 4);
    return v;
}

static int setup_offsets(void);
static PyObject *build_block(PyObject *data, const unsigned char *p, PyObject *rec);
static PyObject *setup(PyObject *self, PyObject *args) {
    (void)self;
    PyObject *enc, *dec, *block, *plain, *wire, *nd, *f8, *probe, *fallback, *encode_fallback;
    unsigned long long probe_addr;
    if (!PyArg_ParseTuple(args, "O!O!OOOOOOKOO", &PyDict_Type, &enc, &PyDict_Type, &dec, &block, &plain, &wire,
                          &nd, &f8, &probe, &probe_addr, &fallback, &encode_fallback))
        return NULL;
    if (!PyType_Check(block) || !PyType_Check(wire) || !PyType_Check(plain) || !PyType_Check(nd)) {
        PyErr_SetString(PyExc_TypeError, "setup: expected the message classes and numpy.ndarray");
        return NULL;
    }
    Py_XSETREF(g_block_type, Py_NewRef(block));
    Py_XSETREF(g_plain_signals, Py_NewRef(plain));
    Py_XSETREF(g_wire_signals, Py_NewRef(wire));
    Py_XSETREF(g_ndarray, Py_NewRef(nd));
    Py_XSETREF(g_f8, Py_NewRef(f8));
    Py_XSETREF(g_fallback, Py_NewRef(fallback));
    Py_XSETREF(g_encode_fallback, Py_NewRef(encode_fallback));
    if (setup_offsets() < 0) return NULL; /* the indexes stay unset: every call returns None */
    /* the probe is a float64 C-contiguous (2, 3) array at probe_addr */
    ArrayFields *af = (ArrayFields *)probe;
    g_arrays_ok = Py_IS_TYPE(probe, (PyTypeObject *)nd) && (unsigned long long)(uintptr_t)af->data == probe_addr
                  && af->nd == 2 && af->dimensions[0] == 2 && af->dimensions[1] == 3 && af->strides[0] == 24
                  && af->strides[1] == 8 && af->descr == f8 && (af->flags & NPY_C_CONTIGUOUS);
    Py_XSETREF(g_enc_index, Py_NewRef(enc));
    Py_XSETREF(g_dec_index, Py_NewRef(dec));
    return PyBool_FromLong(g_arrays_ok);
}

/* An exact int in [lo, hi] as uint64 bits (int64 values two's complement); 0 if it is not one. */
static int int_u64(PyObject *v, uint64_t *out) {
    if (!PyLong_CheckExact(v)) return 0;
    unsigned long long x = PyLong_AsUnsignedLongLong(v);
    if (x == (unsigned long long)-1 && PyErr_Occurred()) {
        PyErr_Clear();
        return 0;
    }
    *out = (uint64_t)x;
    return 1;
}

static int int_i64(PyObject *v, int64_t lo, uint64_t *out) {
    if (!PyLong_CheckExact(v)) return 0;
    int overflow = 0;
    long long x = PyLong_AsLongLongAndOverflow(v, &overflow);
    if (overflow || (x == -1 && PyErr_Occurred())) {
        PyErr_Clear();
        return 0;
    }
    if (x < lo) return 0;
    *out = (uint64_t)x;
    return 1;
}

/* encode_state(block) -> bytes, or None if the block is not a plain one of a registered layout. */
static PyObject *encode_state(PyObject *self, PyObject *msg) {
    (void)self;
#if !PY_LITTLE_ENDIAN
    Py_RETURN_NONE; /* the wire is little-endian: a big-endian host takes the Python path, which converts */
#endif
    if (g_enc_index == NULL || !g_arrays_ok || !Py_IS_TYPE(msg, (PyTypeObject *)g_block_type)) Py_RETURN_NONE;
    /* Strong references throughout: an allocation can run the garbage collector, and a lazy signal's
     * __getattr__ runs Python, so another thread could replace a field or clear the index meanwhile. */
    PyObject *f[N_BLOCK_FIELDS] = {NULL}, *result = NULL, *key = NULL, *rec = NULL, *arrays[N_ARRAYS] = {NULL};
    for (int i = 0; i < N_BLOCK_FIELDS; i++)
        if ((f[i] = Py_XNewRef(SLOT(msg, g_block_off[i]))) == NULL) goto decline;
    PyObject *joints = f[F_JOINTS], *faults = f[F_FAULTS];
    if (!PyList_CheckExact(joints) || !PyList_CheckExact(faults) || PyList_GET_SIZE(faults) != 0) goto decline;
    if (!PyUnicode_CheckExact(f[F_RIG]) || !PyUnicode_CheckExact(f[F_ARM]) || !PyUnicode_CheckExact(f[F_MODE])
        || !PyLong_CheckExact(f[F_N]))
        goto decline;
    uint64_t ints[4];
    if (!int_u64(f[F_SEQ], &ints[0]) || !int_i64(f[F_T_NS], INT64_MIN, &ints[1])
        || !int_u64(f[F_FIRST_TICK], &ints[2]) || !int_i64(f[F_DT_NS], 1, &ints[3]))
        goto decline;
    for (int s = 0; s < 2; s++) {
        PyObject *t = (PyObject *)Py_TYPE(f[F_LEADER + s]);
        if (t != g_plain_signals && t != g_wire_signals) goto decline;
    }
    Py_ssize_t nj = PyList_GET_SIZE(joints);
    if ((key = PyTuple_New(4 + nj)) == NULL) goto decline;
    for (int i = 0; i < 4; i++) PyTuple_SET_ITEM(key, i, Py_NewRef(f[F_RIG + i]));
    for (Py_ssize_t i = 0; i < nj; i++) {
        PyObject *s = PyList_GET_ITEM(joints, i);
        if (!PyUnicode_CheckExact(s)) goto decline;
        PyTuple_SET_ITEM(key, 4 + i, Py_NewRef(s));
    }
    if ((rec = Py_XNewRef(PyDict_GetItemWithError(g_enc_index, key))) == NULL) goto decline;
    PyObject *tmpl = PyTuple_GET_ITEM(rec, 0), *blob = PyTuple_GET_ITEM(rec, 1);
    Py_ssize_t size = blob_at(blob, 0), n = blob_at(blob, 1), j = blob_at(blob, 2);
    if (PyBytes_GET_SIZE(tmpl) != size || j != nj) goto decline;
    for (int k = 0; k < N_ARRAYS; k++) {
        PyObject *side = f[F_LEADER + k / 5];
        PyObject *a = SLOT(side, g_sig_off[k % 5]);
        /* a decoded block's signal not read yet is an unset slot: its __getattr__ makes the view */
        a = a != NULL ? Py_NewRef(a) : PyObject_GetAttr(side, s_sig[k % 5]);
        arrays[k] = a;
        if (a == NULL || (PyObject *)Py_TYPE(a) != g_ndarray) goto decline;
        ArrayFields *af = (ArrayFields *)a;
        if (af->descr != g_f8 || af->nd != 2 || af->dimensions[0] != n || af->dimensions[1] != j
            || !(af->flags & NPY_C_CONTIGUOUS))
            goto decline; /* another dtype, shape or memory order: the Python path converts or refuses */
    }
    if ((result = PyBytes_FromStringAndSize(PyBytes_AS_STRING(tmpl), size)) == NULL) goto decline;
    unsigned char *out = (unsigned char *)PyBytes_AS_STRING(result);
    for (int i = 0; i < 4; i++) wr_be64(out + blob_at(blob, 3 + i), ints[i]);
    Py_ssize_t nbytes = n * j * 8;
    for (int k = 0; k < N_ARRAYS; k++)
        memcpy(out + blob_at(blob, ENC_HDR + k), ((ArrayFields *)arrays[k])->data, (size_t)nbytes);
    goto done;
decline:
    PyErr_Clear();
    Py_CLEAR(result);
    result = Py_NewRef(Py_None);
done:
    for (int k = 0; k < N_ARRAYS; k++) Py_XDECREF(arrays[k]);
    for (int i = 0; i < N_BLOCK_FIELDS; i++) Py_XDECREF(f[i]);
    Py_XDECREF(key);
    Py_XDECREF(rec);
    return result;
}

static int slot_offset(PyObject *type, PyObject *name, Py_ssize_t *out) {
    PyObject *d = PyObject_GetAttr(type, name);
    if (d == NULL) return -1;
    int ok = Py_IS_TYPE(d, &PyMemberDescr_Type) && ((PyMemberDescrObject *)d)->d_member->type == T_OBJECT_EX;
    if (ok) *out = ((PyMemberDescrObject *)d)->d_member->offset;
    Py_DECREF(d);
    if (!ok) PyErr_Format(PyExc_TypeError, "%R is not a __slots__ field of %R", name, type);
    return ok ? 0 : -1;
}

static int setup_offsets(void) {
    PyObject *const names[N_BLOCK_FIELDS] = {s_seq, s_t_ns, s_first_tick, s_dt_ns, s_rig, s_arm, s_mode, s_n,
                                             s_joints, s_faults, s_leader, s_follower};
    for (int i = 0; i < N_BLOCK_FIELDS; i++)
        if (slot_offset(g_block_type, names[i], &g_block_off[i]) < 0) return -1;
    if (slot_offset(g_wire_signals, s_buf, &g_buf_off) < 0 || slot_offset(g_wire_signals, s_side, &g_side_off) < 0)
        return -1;
    for (int i = 0; i < 5; i++)
        if (slot_offset(g_plain_signals, s_sig[i], &g_sig_off[i]) < 0) return -1;
    return 0;
}

static PyObject *new_signals(PyObject *buf, PyObject *side) {
    PyTypeObject *t = (PyTypeObject *)g_wire_signals;
    PyObject *o = t->tp_alloc(t, 0);
    if (o == NULL) return NULL;
    SLOT(o, g_buf_off) = Py_NewRef(buf);
    SLOT(o, g_side_off) = Py_NewRef(side);
    return o;
}

/* decode_state(data) -> JointStateBlock, or None if data is not a block of a registered layout. */
static PyObject *decode_state(PyObject *self, PyObject *data) {
    (void)self;
    if (g_dec_index == NULL || !PyBytes_CheckExact(data)) Py_RETURN_NONE;
    Py_ssize_t size = PyBytes_GET_SIZE(data);
    PyObject *k = PyLong_FromSsize_t(size);
    if (k == NULL) return NULL;
    PyObject *group = PyDict_GetItemWithError(g_dec_index, k); /* borrowed */
    Py_DECREF(k);
    if (group == NULL) {
        if (PyErr_Occurred()) return NULL;
        Py_RETURN_NONE;
    }
    if (!PyList_CheckExact(group)) Py_RETURN_NONE;
    const unsigned char *p = (const unsigned char *)PyBytes_AS_STRING(data);
    PyObject *rec = NULL;
    for (Py_ssize_t g = 0; g < PyList_GET_SIZE(group) && rec == NULL; g++) {
        PyObject *r = PyList_GET_ITEM(group, g);
        /* the constant stretches back to back, and where each sits in the message */
        const char *c = PyBytes_AS_STRING(PyTuple_GET_ITEM(r, 0));
        PyObject *blob = PyTuple_GET_ITEM(r, 1);
        int32_t spans = blob_at(blob, 4);
        int ok = 1;
        for (int32_t i = 0; i < spans && ok; i++) {
            int32_t start = blob_at(blob, 5 + 2 * i), len = blob_at(blob, 6 + 2 * i);
            ok = memcmp(p + start, c, (size_t)len) == 0;
            c += len;
        }
        if (ok) rec = r;
    }
    if (rec == NULL) Py_RETURN_NONE;
    /* held: an allocation can run the garbage collector, and a finalizer could then clear the index */
    Py_INCREF(rec);
    PyObject *out = build_block(data, p, rec);
    Py_DECREF(rec);
    return out;
}

/* The block in data, whose constant stretches match rec (None if dt_ns is not positive). */
static PyObject *build_block(PyObject *data, const unsigned char *p, PyObject *rec) {
    PyObject *blob = PyTuple_GET_ITEM(rec, 1), *key = PyTuple_GET_ITEM(rec, 2);
    uint64_t seq = rd_be64(p + blob_at(blob, 0)), first_tick = rd_be64(p + blob_at(blob, 2));
    int64_t t_ns = (int64_t)rd_be64(p + blob_at(blob, 1)), dt_ns = (int64_t)rd_be64(p + blob_at(blob, 3));
    if (dt_ns < 1) Py_RETURN_NONE; /* the rules need it positive: the Python path names the field */
    Py_ssize_t nj = PyTuple_GET_SIZE(key) - 4;
    PyObject *v[N_BLOCK_FIELDS];
    v[F_SEQ] = PyLong_FromUnsignedLongLong(seq);
    v[F_T_NS] = PyLong_FromLongLong(t_ns);
    v[F_FIRST_TICK] = PyLong_FromUnsignedLongLong(first_tick);
    v[F_DT_NS] = PyLong_FromLongLong(dt_ns);
    v[F_RIG] = Py_NewRef(PyTuple_GET_ITEM(key, 0));
    v[F_ARM] = Py_NewRef(PyTuple_GET_ITEM(key, 1));
    v[F_MODE] = Py_NewRef(PyTuple_GET_ITEM(key, 2));
    v[F_N] = Py_NewRef(PyTuple_GET_ITEM(key, 3));
    v[F_JOINTS] = PyList_New(nj); /* each block owns its lists */
    if (v[F_JOINTS] != NULL)
        for (Py_ssize_t i = 0; i < nj; i++) PyList_SET_ITEM(v[F_JOINTS], i, Py_NewRef(PyTuple_GET_ITEM(key, 4 + i)));
    v[F_FAULTS] = PyList_New(0);
    v[F_LEADER] = new_signals(data, PyTuple_GET_ITEM(rec, 3));
    v[F_FOLLOWER] = new_signals(data, PyTuple_GET_ITEM(rec, 4));
    PyTypeObject *bt = (PyTypeObject *)g_block_type;
    PyObject *out = bt->tp_alloc(bt, 0);
    int bad = out == NULL;
    for (int i = 0; i < N_BLOCK_FIELDS; i++) bad |= v[i] == NULL;
    if (bad) { /* out of memory: a real error, not bad input */
        for (int i = 0; i < N_BLOCK_FIELDS; i++) Py_XDECREF(v[i]);
        Py_XDECREF(out);
        return NULL;
    }
    for (int i = 0; i < N_BLOCK_FIELDS; i++) SLOT(out, g_block_off[i]) = v[i]; /* steals each reference */
    return out;
}

/* decode_block(data) -> JointStateBlock: decode_state, and for anything it does not take the Python
 * fallback(data, JointStateBlock), which decodes it or raises MessageError. A subscriber's decoder: one C
 * call on the hot path instead of a Python frame and then one. */
static PyObject *decode_block(PyObject *self, PyObject *data) {
    PyObject *out = decode_state(self, data);
    if (out != Py_None) return out;
    Py_DECREF(out);
    if (g_fallback == NULL) {
        PyErr_SetString(PyExc_RuntimeError, "_wirefast.setup() was not called");
        return NULL;
    }
    return PyObject_CallFunctionObjArgs(g_fallback, data, g_block_type, NULL);
}

/* encode_message(msg) -> bytes: encode_state for a plain state block, else the Python fallback(msg), which
 * encodes any message or raises MessageError. A publisher's encoder, for the same reason as decode_block. */
static PyObject *encode_message(PyObject *self, PyObject *msg) {
    if (g_block_type != NULL && Py_IS_TYPE(msg, (PyTypeObject *)g_block_type)) {
        PyObject *out = encode_state(self, msg);
        if (out != Py_None) return out;
        Py_DECREF(out);
    }
    if (g_encode_fallback == NULL) {
        PyErr_SetString(PyExc_RuntimeError, "_wirefast.setup() was not called");
        return NULL;
    }
    return PyObject_CallOneArg(g_encode_fallback, msg);
}

static PyMethodDef methods[] = {
    {"setup", setup, METH_VARARGS,
     "setup(enc_index, dec_index, JointStateBlock, ArmSignals, wire ArmSignals, ndarray, float64 dtype, probe "
     "array, its data address, fallback decode, fallback encode): the layout indexes and classes"},
    {"encode_state", encode_state, METH_O, "encode_state(block) -> bytes, or None for the Python path"},
    {"decode_state", decode_state, METH_O, "decode_state(data) -> JointStateBlock, or None for the Python path"},
    {"decode_block", decode_block, METH_O, "decode_block(data) -> JointStateBlock, else fallback(data, type)"},
    {"encode_message", encode_message, METH_O, "encode_message(msg) -> bytes: the C path, else encode_fallback"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_wirefast", NULL, -1, methods, NULL, NULL, NULL, NULL};

PyMODINIT_FUNC PyInit__wirefast(void) {
    const char *sig[5] = {"pos", "vel", "tau", "i_cmd", "i_meas"};
    for (int i = 0; i < 5; i++)
        if ((s_sig[i] = PyUnicode_InternFromString(sig[i])) == NULL) return NULL;
#define INTERN(var, text) if ((var = PyUnicode_InternFromString(text)) == NULL) return NULL
    INTERN(s_seq, "seq");
    INTERN(s_t_ns, "t_ns");
    INTERN(s_first_tick, "first_tick");
    INTERN(s_dt_ns, "dt_ns");
    INTERN(s_rig, "rig");
    INTERN(s_arm, "arm");
    INTERN(s_mode, "mode");
    INTERN(s_n, "n");
    INTERN(s_joints, "joints");
    INTERN(s_faults, "faults");
    INTERN(s_leader, "leader");
    INTERN(s_follower, "follower");
    INTERN(s_buf, "_buf");
    INTERN(s_side, "_side");
#undef INTERN
    return PyModule_Create(&module);
}
