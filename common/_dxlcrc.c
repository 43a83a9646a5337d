/* common._dxlcrc: the CRC-16 of DYNAMIXEL Protocol 2.0 (CRC-16/BUYPASS: polynomial 0x8005, initial value 0, no
 * reflection, no final xor), one C call per packet.
 *
 * Why C: every 1 kHz cycle of a bus checks the CRC of its status packet and computes one for its sync write, and
 * the protocol emulator does the same on its side. In Python that is a loop over every byte under the GIL, which
 * the concurrent reads of a rig's buses then take in turn (`biact bench dxl` prints the cycle). common/dxl_crc.py
 * keeps the Python table loop as the reference and the fallback where this was not built; the tests hold the two
 * and the dynamixel-sdk's own updateCRC to the same values.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <stdint.h>

static uint16_t g_table[256];

/* crc16(data, n=-1, crc=0) -> int: the CRC of the first n bytes of data (all of it when n < 0), continuing
 * from crc. data: any object with the buffer protocol (bytes, bytearray, memoryview, a numpy array). */
static PyObject *crc16(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (nargs < 1 || nargs > 3) {
        PyErr_SetString(PyExc_TypeError, "crc16(data, n=-1, crc=0) takes 1 to 3 arguments");
        return NULL;
    }
    Py_ssize_t n = -1;
    long crc = 0;
    if (nargs > 1) {
        n = PyLong_AsSsize_t(args[1]);
        if (n == -1 && PyErr_Occurred()) return NULL;
    }
    if (nargs > 2) {
        crc = PyLong_AsLong(args[2]);
        if (crc == -1 && PyErr_Occurred()) return NULL;
        if (crc < 0 || crc > 0xFFFF) {
            PyErr_Format(PyExc_ValueError, "crc16: crc=%ld is not a 16-bit value", crc);
            return NULL;
        }
    }
    Py_buffer view;
    if (PyObject_GetBuffer(args[0], &view, PyBUF_SIMPLE) < 0) return NULL;
    if (n < 0) n = view.len;
    if (n > view.len) {
        PyErr_Format(PyExc_ValueError, "crc16: n=%zd is beyond the data's %zd bytes", n, view.len);
        PyBuffer_Release(&view);
        return NULL;
    }
    const unsigned char *p = (const unsigned char *)view.buf;
    uint16_t c = (uint16_t)crc;
    for (Py_ssize_t i = 0; i < n; i++) c = (uint16_t)((c << 8) ^ g_table[((c >> 8) ^ p[i]) & 0xFF]);
    PyBuffer_Release(&view);
    return PyLong_FromLong(c);
}

static PyMethodDef methods[] = {
    {"crc16", (PyCFunction)(void (*)(void))crc16, METH_FASTCALL,
     "crc16(data, n=-1, crc=0) -> int: DYNAMIXEL Protocol 2.0 CRC of data[:n] (all when n < 0), from crc"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_dxlcrc", NULL, -1, methods, NULL, NULL, NULL, NULL};

PyMODINIT_FUNC PyInit__dxlcrc(void) {
    /* table-driven MSB-first CRC: entry i is the CRC of the byte i shifted through the polynomial 8 times */
    for (int i = 0; i < 256; i++) {
        uint16_t c = (uint16_t)(i << 8);
        for (int k = 0; k < 8; k++) c = (uint16_t)((c & 0x8000) ? ((c << 1) ^ 0x8005) : (c << 1));
        g_table[i] = c;
    }
    return PyModule_Create(&module);
}
