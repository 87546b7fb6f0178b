/* What _wire.c and _cycle.c share (one extension module, lfd_deburr.cell._wire). */
#ifndef LFD_WIRE_H
#define LFD_WIRE_H

#define PY_SSIZE_T_CLEAN
#include <Python.h>

#define MAX_SLOTS 16
#define NUMBER_ROOM 330 /* "%.6f" of the largest double: 309 digits, sign, point, 6 */

#include <stdint.h>
#include <sys/types.h>

typedef struct {
    ssize_t n;              /* bytes read */
    unsigned long long key; /* source (address_key) */
    double arrived;         /* monotonic s */
} datagram;

typedef struct {
    unsigned char newest[1024];
    double arrived; /* of newest; -inf if none */
    long n_ok, n_foreign, n_wrong;
} drained;

/* Wait up to timeout_s for one datagram on fd (GIL released) and read it into buf.
 * 1: read; 0: timeout or a transient error; -1: exception set. */
int lfd_wait_and_read(int fd, double timeout_s, unsigned char *buf, Py_ssize_t bufsize,
                      datagram *out);

/* Read every datagram waiting on fd; keep the newest of exactly size bytes from want. */
void lfd_drain(int fd, unsigned long long want, Py_ssize_t size, drained *d);

/* 1 and the IPOC when data[0:len] is a canonical RSI <Rob> packet (scan_rob's subset),
 * else 0: the general parser decides. */
int lfd_scan_ipoc(const unsigned char *data, Py_ssize_t len, unsigned long long *ipoc);

/* render()'s writer: parts (a tuple of n + 2 bytes) around n numbers and the counter. */
char *lfd_render_into(char *w, PyObject *parts, const double *numbers, Py_ssize_t n,
                      unsigned long long counter);

/* ABB EGM (_egm.c): 1 and the header's seqno and tm when data[0:len] is a canonical
 * EgmRobot of type DATA, else 0 (the protobuf runtime decides); the EgmSensor answer (a
 * planned pose: pos mm, euler deg x y z) into out (EGM_SENSOR_ROOM bytes), its length. */
#define EGM_SENSOR_ROOM 96
int lfd_scan_egm(const unsigned char *data, Py_ssize_t len, uint32_t *seqno, uint32_t *tm);
Py_ssize_t lfd_write_egm_sensor(char *out, uint32_t seqno, uint32_t tm, const double pos[3],
                                const double eul[3]);
PyObject *lfd_scan_egm_py(PyObject *self, PyObject *arg);
PyObject *lfd_render_egm_py(PyObject *self, PyObject *const *args, Py_ssize_t nargs);

/* Adds the Cycle type (_cycle.c) to the module. */
int lfd_add_cycle_type(PyObject *module);

#endif
