/* ABB EGM on the compiled path: recognise a canonical EgmRobot (its header's seqno and tm)
 * and write the EgmSensor answer (a planned pose), for the bridge's common cycle.
 *
 * Like scan_rob, the recogniser decides nothing: it accepts a strict subset of what the
 * protobuf runtime parses (lfd_deburr/cell/egm.py, parse_robot) and returns 0 for anything
 * else, which then goes to the runtime. The subset, walked against egm.proto's declarations
 * (the table below, pinned to the .proto by tests/test_cell_cycle.py):
 *
 *   - every declared field with its declared wire type (a repeated double packed or not),
 *     a non-repeated field at most once, every required field of a sub-message present;
 *   - enum values declared in the .proto, bools 0 or 1, uint32 values below 2**32;
 *   - undeclared fields skipped by their wire type (varint, fixed64, length-delimited,
 *     fixed32), as the runtime keeps them; groups, field number 0 and bad wire types
 *     refused;
 *   - a header with seqno, and mtype DATA (what parse_robot demands).
 *
 * Reads only inside [data, data + len). The writer's bytes are SerializeToString's for the
 * same values (tested).
 */
#include "_wire.h"

#include <math.h>
#include <stdint.h>
#include <string.h>

#if defined(__BYTE_ORDER__) && __BYTE_ORDER__ != __ORDER_LITTLE_ENDIAN__
#error "the EGM writer copies doubles as little-endian, the wire's order"
#endif

#define EGM_MAX_PACKET 16384 /* = egm.MAX_PACKET */
#define MAX_DEPTH 6

enum kind { K_U32, K_U64, K_ENUM, K_BOOL, K_DOUBLE, K_DOUBLES, K_MESSAGE };

struct message;

typedef struct {
    uint32_t number;
    enum kind kind;
    int required;
    uint64_t enum_max;          /* K_ENUM: values 0 .. enum_max */
    const struct message *sub;  /* K_MESSAGE */
    int capture;                /* 1 seqno, 2 tm, 3 mtype (the header's) */
} field;

typedef struct message {
    const field *fields;
    int n;
} message;

#define F(num, k) {num, k, 0, 0, NULL, 0}
#define R(num, k) {num, k, 1, 0, NULL, 0}

static const field cartesian_f[] = {R(1, K_DOUBLE), R(2, K_DOUBLE), R(3, K_DOUBLE)};
static const message cartesian = {cartesian_f, 3};
static const field quaternion_f[] = {R(1, K_DOUBLE), R(2, K_DOUBLE), R(3, K_DOUBLE),
                                     R(4, K_DOUBLE)};
static const message quaternion = {quaternion_f, 4};
static const message euler = {cartesian_f, 3}; /* EgmEuler: x y z, as EgmCartesian */
static const field clock_f[] = {R(1, K_U64), R(2, K_U64)};
static const message clock_m = {clock_f, 2};
static const field pose_f[] = {{1, K_MESSAGE, 0, 0, &cartesian, 0},
                               {2, K_MESSAGE, 0, 0, &quaternion, 0},
                               {3, K_MESSAGE, 0, 0, &euler, 0}};
static const message pose = {pose_f, 3};
static const field joints_f[] = {F(1, K_DOUBLES)};
static const message joints = {joints_f, 1};
static const field planned_f[] = {{1, K_MESSAGE, 0, 0, &joints, 0},
                                  {2, K_MESSAGE, 0, 0, &pose, 0},
                                  {3, K_MESSAGE, 0, 0, &joints, 0},
                                  {4, K_MESSAGE, 0, 0, &clock_m, 0}};
static const message planned = {planned_f, 4}; /* EgmPlanned and EgmFeedBack alike */
static const field header_f[] = {{1, K_U32, 0, 0, NULL, 1},
                                 {2, K_U32, 0, 0, NULL, 2},
                                 {3, K_ENUM, 0, 4, NULL, 3}};
static const message header = {header_f, 3};
static const field motor_f[] = {{1, K_ENUM, 1, 2, NULL, 0}};
static const message motor = {motor_f, 1};
static const field mci_f[] = {{1, K_ENUM, 1, 3, NULL, 0}};
static const message mci = {mci_f, 1};
static const field force_f[] = {F(1, K_DOUBLES)};
static const message force = {force_f, 1};
static const field robot_f[] = {{1, K_MESSAGE, 0, 0, &header, 0},
                                {2, K_MESSAGE, 0, 0, &planned, 0},
                                {3, K_MESSAGE, 0, 0, &planned, 0},
                                {4, K_MESSAGE, 0, 0, &motor, 0},
                                {5, K_MESSAGE, 0, 0, &mci, 0},
                                F(6, K_BOOL),
                                {9, K_MESSAGE, 0, 0, &force, 0}};
static const message robot = {robot_f, 7};

typedef struct {
    uint64_t values[4]; /* by capture */
    int seen[4];
} captured;

/* a varint of at most 10 bytes whose value fits 64 bits; 0 when not */
static int
read_varint(const unsigned char **p, const unsigned char *end, uint64_t *out)
{
    uint64_t v = 0;
    for (int i = 0; i < 10; i++) {
        if (*p >= end)
            return 0;
        unsigned char b = *(*p)++;
        if (i == 9 && b > 1)
            return 0;
        v |= (uint64_t)(b & 0x7f) << (7 * i);
        if (!(b & 0x80)) {
            *out = v;
            return 1;
        }
    }
    return 0;
}

static int
walk(const unsigned char *p, const unsigned char *end, const message *m, int depth,
     captured *cap)
{
    uint32_t seen = 0; /* bit i: field i of m */
    if (depth > MAX_DEPTH)
        return 0;
    while (p < end) {
        uint64_t tag, v, length;
        if (!read_varint(&p, end, &tag) || tag > 0xFFFFFFFFULL)
            return 0;
        uint32_t number = (uint32_t)(tag >> 3), wire = (uint32_t)(tag & 7);
        if (number == 0 || number > 536870911u)
            return 0;
        const field *f = NULL;
        int index = 0;
        for (int i = 0; i < m->n; i++)
            if (m->fields[i].number == number) {
                f = &m->fields[i];
                index = i;
            }
        if (f == NULL) { /* undeclared: skipped by its wire type */
            switch (wire) {
            case 0:
                if (!read_varint(&p, end, &v))
                    return 0;
                break;
            case 1:
                if (end - p < 8)
                    return 0;
                p += 8;
                break;
            case 2:
                if (!read_varint(&p, end, &length) || length > (uint64_t)(end - p))
                    return 0;
                p += length;
                break;
            case 5:
                if (end - p < 4)
                    return 0;
                p += 4;
                break;
            default: /* groups (3, 4) and 6, 7 */
                return 0;
            }
            continue;
        }
        if (f->kind != K_DOUBLES && (seen >> index) & 1)
            return 0; /* a second occurrence: the runtime merges; not canonical */
        seen |= 1u << index;
        switch (f->kind) {
        case K_U32:
        case K_U64:
        case K_ENUM:
        case K_BOOL:
            if (wire != 0 || !read_varint(&p, end, &v))
                return 0;
            if ((f->kind == K_U32 && v > 0xFFFFFFFFULL) || (f->kind == K_ENUM && v > f->enum_max) ||
                (f->kind == K_BOOL && v > 1))
                return 0;
            if (f->capture) {
                cap->values[f->capture] = v;
                cap->seen[f->capture] = 1;
            }
            break;
        case K_DOUBLE:
            if (wire != 1 || end - p < 8)
                return 0;
            p += 8;
            break;
        case K_DOUBLES:
            if (wire == 1) {
                if (end - p < 8)
                    return 0;
                p += 8;
            }
            else if (wire == 2) {
                if (!read_varint(&p, end, &length) || length > (uint64_t)(end - p) ||
                    length % 8 != 0)
                    return 0;
                p += length;
            }
            else
                return 0;
            break;
        case K_MESSAGE:
            if (wire != 2 || !read_varint(&p, end, &length) || length > (uint64_t)(end - p))
                return 0;
            if (!walk(p, p + length, f->sub, depth + 1, cap))
                return 0;
            p += length;
            break;
        }
    }
    for (int i = 0; i < m->n; i++)
        if (m->fields[i].required && !((seen >> i) & 1))
            return 0;
    return 1;
}

int
lfd_scan_egm(const unsigned char *data, Py_ssize_t len, uint32_t *seqno, uint32_t *tm)
{
    captured cap;
    memset(&cap, 0, sizeof cap);
    if (len > EGM_MAX_PACKET || !walk(data, data + len, &robot, 0, &cap))
        return 0;
    /* the header's fields are captured only inside the header (field 1 of EgmRobot): no
     * other message of the table has a capture */
    if (!cap.seen[1] || !cap.seen[3] || cap.values[3] != 2) /* seqno; mtype DATA */
        return 0;
    *seqno = (uint32_t)cap.values[1];
    *tm = cap.seen[2] ? (uint32_t)cap.values[2] : 0;
    return 1;
}

/* ------------------------------------------------------------------------- the writer */

static char *
put_varint(char *w, uint64_t v)
{
    while (v >= 0x80) {
        *w++ = (char)((v & 0x7f) | 0x80);
        v >>= 7;
    }
    *w++ = (char)v;
    return w;
}

static char *
put_xyz(char *w, int number, const double v[3])
{
    *w++ = (char)(number << 3 | 2);
    *w++ = 27; /* three tagged doubles */
    for (int i = 0; i < 3; i++) {
        double x = isfinite(v[i]) ? v[i] : 0.0; /* egm._finite */
        *w++ = (char)((i + 1) << 3 | 1);
        memcpy(w, &x, 8); /* little-endian, as the wire */
        w += 8;
    }
    return w;
}

Py_ssize_t
lfd_write_egm_sensor(char *out, uint32_t seqno, uint32_t tm, const double pos[3],
                     const double eul[3])
{
    char head[16], *h = head;
    *h++ = 0x08;
    h = put_varint(h, seqno);
    *h++ = 0x10;
    h = put_varint(h, tm);
    *h++ = 0x18;
    *h++ = 3; /* MSGTYPE_CORRECTION */
    char *w = out;
    *w++ = 0x0a;
    *w++ = (char)(h - head);
    memcpy(w, head, (size_t)(h - head));
    w += h - head;
    *w++ = 0x12; /* planned */
    *w++ = 60;   /* cartesian: 2 + 2 × 29 */
    *w++ = 0x12; /* cartesian */
    *w++ = 58;   /* pos, euler: 2 × 29 */
    w = put_xyz(w, 1, pos);
    w = put_xyz(w, 3, eul);
    return w - out;
}

PyObject *
lfd_scan_egm_py(PyObject *Py_UNUSED(self), PyObject *arg)
{
    Py_buffer view;
    if (PyObject_GetBuffer(arg, &view, PyBUF_SIMPLE) < 0)
        return NULL;
    uint32_t seqno, tm;
    int ok = lfd_scan_egm(view.buf, view.len, &seqno, &tm);
    PyBuffer_Release(&view);
    if (!ok)
        Py_RETURN_NONE;
    return Py_BuildValue("(kk)", (unsigned long)seqno, (unsigned long)tm);
}

PyObject *
lfd_render_egm_py(PyObject *Py_UNUSED(self), PyObject *const *args, Py_ssize_t nargs)
{
    double pos[3], eul[3];
    if (nargs != 8) {
        PyErr_SetString(PyExc_TypeError, "render_egm(seqno, tm, x, y, z, ex, ey, ez)");
        return NULL;
    }
    unsigned long long seqno = PyLong_AsUnsignedLongLongMask(args[0]);
    unsigned long long tm = PyLong_AsUnsignedLongLongMask(args[1]);
    if (PyErr_Occurred())
        return NULL;
    for (int i = 0; i < 3; i++) {
        pos[i] = PyFloat_AsDouble(args[2 + i]);
        eul[i] = PyFloat_AsDouble(args[5 + i]);
    }
    if (PyErr_Occurred())
        return NULL;
    char out[EGM_SENSOR_ROOM];
    Py_ssize_t n = lfd_write_egm_sensor(out, (uint32_t)seqno, (uint32_t)tm, pos, eul);
    return PyBytes_FromStringAndSize(out, n);
}
