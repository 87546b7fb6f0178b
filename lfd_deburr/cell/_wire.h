/* What _wire.c and _cycle.c share (one extension module, lfd_deburr.cell._wire). */
#ifndef LFD_WIRE_H
#define LFD_WIRE_H

#define PY_SSIZE_T_CLEAN
#include <Python.h>

#define MAX_SLOTS 16
#define NUMBER_ROOM 330 /* "%.6f" of the largest double: 309 digits, sign, point, 6 */

/* 1 and the IPOC when data[0:len] is a canonical RSI <Rob> packet (scan_rob's subset),
 * else 0: the general parser decides. */
int lfd_scan_ipoc(const unsigned char *data, Py_ssize_t len, unsigned long long *ipoc);

/* render()'s writer: parts (a tuple of n + 2 bytes) around n numbers and the counter. */
char *lfd_render_into(char *w, PyObject *parts, const double *numbers, Py_ssize_t n,
                      unsigned long long counter);

/* Adds the Cycle type (_cycle.c) to the module. */
int lfd_add_cycle_type(PyObject *module);

#endif
