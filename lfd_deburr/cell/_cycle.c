/* The bridge's common cycle, compiled: a DMP-L / DMP-AL compensator's guarded step (the
 * guard, the law, the output clamp), the frame mapping, relative increments and the answer
 * (RSI's template or EGM's EgmSensor), and the fast path that serves a canonical RSI or EGM
 * packet with a fresh Net F/T record from receive to send without entering the interpreter.
 *
 * This is a twin, not a second design. Every rule lives in Python and is written there
 * first; each function below transcribes one Python function operation for operation, in
 * the same order, so that the results are the same doubles:
 *
 *   guarded_step   control.base.GuardedStep._advance (+ Policy.hold / release)
 *   law            control.compensator.DeflectionCompensator._compile's step
 *   table_eval     force_models.table.ForceTable._make_evaluator (and .std)
 *   bound, clamp   control.limits.bound, OutputClamp._compile's clamp
 *   to_frame       cell.frames.CorrectionFrame.to_frame
 *   forces         cell.frames.WrenchToForces.of_counts
 *   render_answer  cell.cycle.PassState.answer (step/hold/release, frame, relative, render)
 *   continues      cell.cycle.counter_verdict's ACCEPT (anything else: not served)
 *   record_fault   cell.netft.record_fault
 *   serve_common   cell.bridge's serve for the common case (everything else: not served)
 *
 * tests/test_cell_cycle.py holds each to its Python original bit for bit (hypothesis
 * streams with NaN, stale and gapped times, forces beyond the limit, random limits, tables
 * and offsets) and a whole bridge pass compiled to the same pass in Python, byte for byte.
 * Built with -ffp-contract=off: no fused multiply-add may change a rounding.
 */
#include "_wire.h"

#include <structmember.h>

#include <arpa/inet.h>
#include <errno.h>
#include <math.h>
#include <netinet/in.h>
#include <stdint.h>
#include <limits.h>
#include <string.h>
#include <sys/socket.h>
#include <time.h>

/* control.base.Flag bits */
#define FORCE_LIMIT 1
#define EXTRAPOLATING 2
#define CLAMPED 4
#define STALE 8
#define INVALID_INPUT 16
#define UNCERTAIN 32
#define MODEL_ERROR 64
#define GAP 128

/* modes of answer(): the bridge's F/T watchdog (bridge module doc, step 4) */
#define MODE_STEP 0
#define MODE_HOLD 1
#define MODE_RELEASE 2

#define DEG (M_PI / 180.0) /* = math.pi / 180.0 */
#define RECORD_SIZE 36     /* = netft.RECORD_SIZE */

typedef struct {
    double dz, dv, dx;
    int flags;
} correction;

typedef struct {
    Py_buffer values, std; /* std.obj NULL: no predictive std */
    Py_ssize_t n;
    double scale, w_max;
    int two, used;
} table;

typedef struct {
    PyObject_HEAD
    /* guard */
    double dt, max_elapsed, t_prev;
    correction last;     /* GuardedStep._last: what the guards hold */
    correction answered; /* what the last cycle answered (a hold's flags differ) */
    /* law (DeflectionCompensator.law_constants) */
    table tz, tv;
    double rate_z, rate_v, inv_alpha_z, inv_alpha_v, decay_z, decay_v, d_x, d_z;
    double law_max_dv, law_step_v, fn_lo, fn_hi, force_limit, ft_hi, std_threshold;
    int angular, has_offset, has_std;
    double z0, v, dv_prev;
    /* clamp (OutputClamp.bounds) */
    double max_dz, max_dv, step_z, step_v;
    double pz, pv, px;
    /* frame (CorrectionFrame) */
    double r[9], frame_dx, frame_dz;
    int tip;
    /* forces (WrenchToForces.count_coefficients) */
    double f_scale, f0[3], rz[3], ry[3];
    /* answer */
    PyObject *parts; /* tuple of bytes: the RSI template */
    char *out;       /* the answer is rendered here (room for any values) */
    Py_ssize_t out_len;
    Py_ssize_t order[6], n_slots;
    int relative;
    double sent[6];
    /* fast path */
    int fd, initialised; /* fd < 0: no fast path */
    double hold_s, ramp_s;
    int egm; /* the protocol: EGM (EgmSensor answers) or RSI (the template) */
    /* counting (cycle.counter_verdict): the counter's step, the configured cycle (s) */
    unsigned long long step;
    double dt_config, jump_slack, period_gain;
    /* the pass's state, shared with the bridge's Python serve */
    int has_controller, has_last_counter, has_rdt_seq, sensor_ok;
    unsigned long long controller, last_counter;
    uint32_t last_tm, rdt_seq;
    PyObject *last_answer;
    PyObject *pending; /* None, or the (counter, arrival, tm) that broke the sequence */
    double fn, ft, ft_time, packet_time;
    double last_arrival, law_t, period, last_sent;
} Cycle;

/* ------------------------------------------------------------------- the law's parts */

static double
table_eval(const table *t, double fn, double ft)
{
    const double *v = t->values.buf;
    Py_ssize_t n1 = t->n - 1;
    double u = fn * t->scale;
    if (u <= 0.0 || u >= (double)n1)
        return 0.0;
    if (!t->two) {
        Py_ssize_t i = (Py_ssize_t)u;
        double lo = v[i];
        return lo + (v[i + 1] - lo) * (u - (double)i);
    }
    double w = ft * t->scale;
    w = w <= 0.0 ? 0.0 : (w >= (double)n1 ? t->w_max : w);
    Py_ssize_t i = (Py_ssize_t)u, j = (Py_ssize_t)w;
    double a = u - (double)i, b = w - (double)j;
    Py_ssize_t k = i * t->n + j;
    double top = v[k] + (v[k + 1] - v[k]) * b;
    k += t->n;
    double bottom = v[k] + (v[k + 1] - v[k]) * b;
    return top + (bottom - top) * a;
}

static double
table_std(const table *t, double fn, double ft)
{
    const double *s = t->std.buf;
    double n1 = (double)(t->n - 1);
    double u = fn * t->scale;
    u = u < 0.0 ? 0.0 : (u > n1 ? n1 : u);
    if (!t->two)
        return s[(Py_ssize_t)u];
    double w = ft * t->scale;
    w = w < 0.0 ? 0.0 : (w > n1 ? n1 : w);
    return s[(Py_ssize_t)u * t->n + (Py_ssize_t)w];
}

static double
bound(double value, double previous, double max_abs, double max_step, int *bits)
{
    *bits = 0;
    if (value - previous > max_step) {
        value = previous + max_step;
        *bits = CLAMPED;
    }
    else if (previous - value > max_step) {
        value = previous - max_step;
        *bits = CLAMPED;
    }
    if (value > max_abs) {
        value = max_abs;
        *bits = CLAMPED;
    }
    else if (value < -max_abs) {
        value = -max_abs;
        *bits = CLAMPED;
    }
    return value;
}

static correction
law(Cycle *c, double elapsed, double fn, double ft)
{
    int flags, bits;
    if (fn >= c->force_limit) {
        c->z0 = c->v = 0.0;
        if (!c->angular)
            return (correction){0.0, 0.0, 0.0, FORCE_LIMIT};
        flags = FORCE_LIMIT;
    }
    else {
        flags = (fn < c->fn_lo || fn > c->fn_hi || ft > c->ft_hi) ? EXTRAPOLATING : 0;
        if (c->has_std && table_std(&c->tz, fn, ft) > c->std_threshold)
            flags |= UNCERTAIN;
        int nominal = elapsed == c->dt;
        double target = table_eval(&c->tz, fn, ft) * c->inv_alpha_z;
        c->z0 = target + (c->z0 - target) * (nominal ? c->decay_z : exp(-c->rate_z * elapsed));
        if (!c->angular)
            return (correction){-c->z0, 0.0, 0.0, flags};
        target = table_eval(&c->tv, fn, ft) * c->inv_alpha_v;
        c->v = target + (c->v - target) * (nominal ? c->decay_v : exp(-c->rate_v * elapsed));
    }
    double dz = -c->z0;
    double dv = bound(-c->v, c->dv_prev, c->law_max_dv, c->law_step_v, &bits);
    c->dv_prev = dv;
    flags |= bits;
    if (!c->has_offset)
        return (correction){dz, dv, 0.0, flags};
    /* compensator.tip_compensation */
    double a = dv * DEG;
    double co = cos(a), s = sin(a);
    double shift_x = c->d_x * (1.0 - co) + c->d_z * s;
    double shift_z = -c->d_x * s + c->d_z * (1.0 - co);
    return (correction){dz + shift_z, dv, shift_x, flags};
}

static correction
clamp(Cycle *c, correction k, int extra)
{
    double dz = k.dz, dv = k.dv, dx = k.dx;
    int bits = extra, b;
    if ((dz - dz) + (dv - dv) + (dx - dx) != 0.0)
        return (correction){c->pz, c->pv, c->px, MODEL_ERROR | extra};
    if (!(-c->max_dz <= dz && dz <= c->max_dz && c->pz - c->step_z <= dz &&
          dz <= c->pz + c->step_z)) {
        dz = bound(dz, c->pz, c->max_dz, c->step_z, &b);
        bits |= b;
    }
    if (!(-c->max_dv <= dv && dv <= c->max_dv && c->pv - c->step_v <= dv &&
          dv <= c->pv + c->step_v)) {
        dv = bound(dv, c->pv, c->max_dv, c->step_v, &b);
        bits |= b;
    }
    if (!(-c->max_dz <= dx && dx <= c->max_dz && c->px - c->step_z <= dx &&
          dx <= c->px + c->step_z)) {
        dx = bound(dx, c->px, c->max_dz, c->step_z, &b);
        bits |= b;
    }
    c->pz = dz;
    c->pv = dv;
    c->px = dx;
    return (correction){dz, dv, dx, k.flags | bits};
}

static correction
flagged(correction k, int flags)
{
    k.flags = flags;
    return k;
}

static correction
guarded_step(Cycle *c, double t, double fn, double ft)
{
    if ((t - t) + (fn - fn) + (ft - ft) != 0.0)
        return flagged(c->last, INVALID_INPUT);
    double elapsed;
    int gap = 0;
    if (c->t_prev != c->t_prev)
        elapsed = c->dt;
    else {
        elapsed = t - c->t_prev;
        if (elapsed <= 0.0)
            return flagged(c->last, STALE);
        if (elapsed > c->max_elapsed) {
            elapsed = c->max_elapsed;
            gap = GAP;
        }
    }
    c->t_prev = t;
    correction k = clamp(c, law(c, elapsed, fn, ft), gap);
    c->last = k;
    return k;
}

static correction
release(Cycle *c)
{
    correction k = clamp(c, (correction){0.0, 0.0, 0.0, 0}, STALE);
    c->last = k;
    return k;
}

static correction
policy_cycle(Cycle *c, int mode, double t, double fn, double ft)
{
    if (mode == MODE_RELEASE)
        c->answered = release(c);
    else if (mode == MODE_HOLD)
        c->answered = flagged(c->last, STALE);
    else
        c->answered = guarded_step(c, t, fn, ft);
    return c->answered;
}

static void
policy_reset(Cycle *c)
{
    c->last = c->answered = (correction){0.0, 0.0, 0.0, 0};
    c->t_prev = Py_NAN;
    c->pz = c->pv = c->px = 0.0;
    c->z0 = c->v = c->dv_prev = 0.0;
}

static void
to_frame(const Cycle *c, double dz, double dv, double dx, double out[6])
{
    const double *r = c->r;
    double r00 = r[0], r01 = r[1], r02 = r[2], r10 = r[3], r11 = r[4], r12 = r[5];
    double r20 = r[6], r21 = r[7], r22 = r[8];
    double a = dv * DEG;
    double co = cos(a), s = sin(a);
    double tx, tz;
    if (c->tip) {
        tx = dx - (c->frame_dx * (1.0 - co) + c->frame_dz * s);
        tz = dz - (-c->frame_dx * s + c->frame_dz * (1.0 - co));
    }
    else {
        tx = dx;
        tz = dz;
    }
    double m00 = r00 * co + r02 * s, m01 = r01, m02 = r02 * co - r00 * s;
    double m10 = r10 * co + r12 * s, m11 = r11, m12 = r12 * co - r10 * s;
    double m20 = r20 * co + r22 * s, m21 = r21, m22 = r22 * co - r20 * s;
    double q00 = m00 * r00 + m01 * r01 + m02 * r02;
    double q10 = m10 * r00 + m11 * r01 + m12 * r02;
    double q20 = m20 * r00 + m21 * r01 + m22 * r02;
    double q21 = m20 * r10 + m21 * r11 + m22 * r12;
    double q22 = m20 * r20 + m21 * r21 + m22 * r22;
    double b = -q20;
    b = b > 1.0 ? 1.0 : (b < -1.0 ? -1.0 : b);
    out[0] = r00 * tx + r02 * tz;
    out[1] = r10 * tx + r12 * tz;
    out[2] = r20 * tx + r22 * tz;
    out[3] = atan2(q10, q00) / DEG;
    out[4] = asin(b) / DEG;
    out[5] = atan2(q21, q22) / DEG;
}

static void
forces(const Cycle *c, double cx, double cy, double cz, double *fn, double *ft)
{
    double fx = cx * c->f_scale - c->f0[0];
    double fy = cy * c->f_scale - c->f0[1];
    double fz = cz * c->f_scale - c->f0[2];
    *fn = c->rz[0] * fx + c->rz[1] * fy + c->rz[2] * fz;
    *ft = -(c->ry[0] * fx + c->ry[1] * fy + c->ry[2] * fz);
}

/* Python's round(x, 6): the correctly rounded decimal, read back (as float.__round__). */
static int
round6(double x, double *out)
{
    char *text = PyOS_double_to_string(x, 'f', 6, 0, NULL);
    if (text == NULL)
        return -1;
    *out = PyOS_string_to_double(text, NULL, NULL);
    PyMem_Free(text);
    return (*out == -1.0 && PyErr_Occurred()) ? -1 : 0;
}

/* One cycle's answer, rendered into c->out (c->out_len bytes): the policy (mode), the
 * frame, relative increments (from the sum of what was sent, at the wire's resolution),
 * the template. -1 with an exception only if the number formatting fails (no memory); the
 * policy's state has then advanced, as when the Python encoder fails after the step. */
static int
render_answer(Cycle *c, int mode, unsigned long long counter, uint32_t tm, double t, double fn,
              double ft)
{
    correction k = policy_cycle(c, mode, t, fn, ft);
    double values[6], out[6], numbers[MAX_SLOTS];
    to_frame(c, k.dz, k.dv, k.dx, values);
    if (c->relative) {
        for (int i = 0; i < 6; i++)
            if (round6(values[i] - c->sent[i], &out[i]) < 0)
                return -1;
        for (int i = 0; i < 6; i++)
            c->sent[i] = c->sent[i] + out[i];
    }
    else
        memcpy(out, values, sizeof out);
    if (c->egm) { /* egm.encode_sensor(counter, tm, out[:3], (out[5], out[4], out[3])) */
        double euler[3] = {out[5], out[4], out[3]};
        c->out_len = lfd_write_egm_sensor(c->out, (uint32_t)counter, tm, out, euler);
        return 0;
    }
    for (Py_ssize_t i = 0; i < c->n_slots; i++) {
        double v = out[c->order[i]];
        numbers[i] = isfinite(v) ? v : 0.0;
    }
    c->out_len = lfd_render_into(c->out, c->parts, numbers, c->n_slots, counter) - c->out;
    return 0;
}

static PyObject *
correction_tuple(correction k)
{
    return Py_BuildValue("(dddi)", k.dz, k.dv, k.dx, k.flags);
}

/* ------------------------------------------------------------------- construction */

static int
read_doubles(PyObject *seq, double *out, Py_ssize_t n, const char *what)
{
    if (!PyTuple_Check(seq) || PyTuple_GET_SIZE(seq) != n) {
        PyErr_Format(PyExc_ValueError, "%s must be a tuple of %zd numbers", what, n);
        return -1;
    }
    for (Py_ssize_t i = 0; i < n; i++) {
        out[i] = PyFloat_AsDouble(PyTuple_GET_ITEM(seq, i));
        if (out[i] == -1.0 && PyErr_Occurred())
            return -1;
    }
    return 0;
}

static int
read_table(PyObject *spec, table *t, const char *what)
{
    PyObject *values, *std;
    Py_ssize_t n;
    double scale;
    int two;
    if (!PyArg_ParseTuple(spec, "OndOp", &values, &n, &scale, &std, &two))
        return -1;
    if (n < 2 || n > 1 << 14 || !(scale > 0.0) || !isfinite(scale)) {
        PyErr_Format(PyExc_ValueError, "%s: nodes must be 2..16384 and scale > 0", what);
        return -1;
    }
    Py_ssize_t count = two ? n * n : n;
    if (PyObject_GetBuffer(values, &t->values, PyBUF_FORMAT | PyBUF_C_CONTIGUOUS) < 0)
        return -1;
    t->used = 1;
    if (t->values.itemsize != sizeof(double) || strcmp(t->values.format, "d") != 0 ||
        t->values.len != count * (Py_ssize_t)sizeof(double)) {
        PyErr_Format(PyExc_ValueError, "%s: values must be %zd doubles", what, count);
        return -1;
    }
    if (std != Py_None) {
        if (PyObject_GetBuffer(std, &t->std, PyBUF_FORMAT | PyBUF_C_CONTIGUOUS) < 0)
            return -1;
        if (t->std.itemsize != sizeof(double) || strcmp(t->std.format, "d") != 0 ||
            t->std.len != count * (Py_ssize_t)sizeof(double)) {
            PyErr_Format(PyExc_ValueError, "%s: std must be %zd doubles", what, count);
            return -1;
        }
    }
    t->n = n;
    t->scale = scale;
    t->two = two;
    t->w_max = (double)(n - 1) - 1e-9;
    return 0;
}

static void
release_table(table *t)
{
    if (!t->used)
        return;
    if (t->values.obj != NULL)
        PyBuffer_Release(&t->values);
    if (t->std.obj != NULL)
        PyBuffer_Release(&t->std);
    t->used = 0;
}

/* PassState.reset's pass state (the policy apart): no controller, no force, nothing sent */
static void
pass_reset(Cycle *c)
{
    memset(c->sent, 0, sizeof c->sent);
    c->has_controller = c->has_last_counter = c->has_rdt_seq = 0;
    c->sensor_ok = 1;
    c->fn = c->ft = Py_NAN;
    c->ft_time = -Py_HUGE_VAL;
    c->last_arrival = c->law_t = 0.0;
    c->period = c->dt_config;
    c->last_tm = 0;
    c->last_sent = -Py_HUGE_VAL;
}

/* The law's numbers, by name: the keys of DeflectionCompensator.law_constants() (Python),
 * read once when the cycle is built; a key missing, or one this twin does not read, is
 * refused there, so a change to the law on one side cannot pass unnoticed on the other. */
enum {
    L_DT, L_RATE_Z, L_RATE_V, L_INV_ALPHA_Z, L_INV_ALPHA_V, L_DECAY_Z, L_DECAY_V, L_D_X, L_D_Z,
    L_MAX_DV, L_STEP_V, L_FN_LO, L_FN_HI, L_FORCE_LIMIT, L_FT_HI, L_STD_THRESHOLD, L_ANGULAR,
    N_LAW
};
static const char *const LAW_NAMES[N_LAW] = {
    [L_DT] = "dt",
    [L_RATE_Z] = "rate_z",
    [L_RATE_V] = "rate_v",
    [L_INV_ALPHA_Z] = "inv_alpha_z",
    [L_INV_ALPHA_V] = "inv_alpha_v",
    [L_DECAY_Z] = "decay_z",
    [L_DECAY_V] = "decay_v",
    [L_D_X] = "d_x",
    [L_D_Z] = "d_z",
    [L_MAX_DV] = "max_dv",
    [L_STEP_V] = "step_v",
    [L_FN_LO] = "fn_lo",
    [L_FN_HI] = "fn_hi",
    [L_FORCE_LIMIT] = "force_limit",
    [L_FT_HI] = "ft_hi",
    [L_STD_THRESHOLD] = "std_threshold",
    [L_ANGULAR] = "angular",
};

static int
read_named(PyObject *map, const char *const *names, double *out, Py_ssize_t n, const char *what)
{
    if (!PyDict_Check(map)) {
        PyErr_Format(PyExc_TypeError, "%s must be a dict of named numbers", what);
        return -1;
    }
    for (Py_ssize_t i = 0; i < n; i++) {
        PyObject *v = PyDict_GetItemString(map, names[i]); /* borrowed */
        if (v == NULL) {
            PyErr_Format(PyExc_ValueError, "%s: no '%s'", what, names[i]);
            return -1;
        }
        out[i] = PyFloat_AsDouble(v);
        if (out[i] == -1.0 && PyErr_Occurred())
            return -1;
    }
    if (PyDict_Size(map) != n) {
        PyErr_Format(PyExc_ValueError, "%s: %zd keys, this twin reads %zd (a law parameter it "
                     "does not know)", what, PyDict_Size(map), n);
        return -1;
    }
    return 0;
}

static int
Cycle_init(Cycle *self, PyObject *args, PyObject *kwargs)
{
    static char *names[] = {"guard",    "law",   "table_z", "table_v", "clamp",
                            "frame",    "forces", "parts",  "order",   "relative",
                            "fd",       "watchdog", "counting", "egm", NULL};
    PyObject *guard, *lawk, *tz, *tv, *clampk, *frame, *force, *parts, *order, *watchdog;
    PyObject *counting;
    int relative, fd, egm = 0;
    if (self->initialised) {
        PyErr_SetString(PyExc_TypeError, "a Cycle is built once");
        return -1;
    }
    self->initialised = 1; /* even if this fails: the half-built parts are freed once */
    if (!PyArg_ParseTupleAndKeywords(args, kwargs, "OOOOOOOOOpiOO|p", names, &guard, &lawk,
                                     &tz, &tv, &clampk, &frame, &force, &parts, &order,
                                     &relative, &fd, &watchdog, &counting, &egm))
        return -1;
    double g[2], k[N_LAW], cl[4], fr[12], fo[10], wd[2], co[4];
    if (read_doubles(counting, co, 4, "counting") < 0)
        return -1;
    if (!(co[0] >= 1.0 && co[0] <= 1000.0 && co[0] == floor(co[0])) || !(co[1] > 0.0)) {
        PyErr_SetString(PyExc_ValueError, "counting: a step 1..1000 and dt > 0");
        return -1;
    }
    self->step = (unsigned long long)co[0];
    self->dt_config = co[1];
    self->jump_slack = co[2];
    self->period_gain = co[3];
    if (read_doubles(guard, g, 2, "guard") < 0 || read_named(lawk, LAW_NAMES, k, N_LAW, "law") < 0 ||
        read_doubles(clampk, cl, 4, "clamp") < 0 || read_doubles(frame, fr, 12, "frame") < 0 ||
        read_doubles(force, fo, 10, "forces") < 0 ||
        read_doubles(watchdog, wd, 2, "watchdog") < 0)
        return -1;
    if (!(g[0] > 0.0) || !(g[1] >= g[0])) {
        PyErr_SetString(PyExc_ValueError, "guard: dt > 0 and max_elapsed >= dt");
        return -1;
    }
    for (int i = 0; i < 4; i++)
        if (!(cl[i] > 0.0)) { /* NaN refused; inf is Limits.unbounded */
            PyErr_SetString(PyExc_ValueError, "clamp: bounds must be > 0");
            return -1;
        }
    if (k[L_DT] != g[0]) {
        PyErr_SetString(PyExc_ValueError, "law: its dt is not the guard's");
        return -1;
    }
    self->dt = g[0];
    self->max_elapsed = g[1];
    self->rate_z = k[L_RATE_Z];
    self->rate_v = k[L_RATE_V];
    self->inv_alpha_z = k[L_INV_ALPHA_Z];
    self->inv_alpha_v = k[L_INV_ALPHA_V];
    self->decay_z = k[L_DECAY_Z];
    self->decay_v = k[L_DECAY_V];
    self->d_x = k[L_D_X];
    self->d_z = k[L_D_Z];
    self->law_max_dv = k[L_MAX_DV];
    self->law_step_v = k[L_STEP_V];
    self->fn_lo = k[L_FN_LO];
    self->fn_hi = k[L_FN_HI];
    self->force_limit = k[L_FORCE_LIMIT];
    self->ft_hi = k[L_FT_HI];
    self->std_threshold = k[L_STD_THRESHOLD];
    self->angular = k[L_ANGULAR] != 0.0;
    self->has_offset = self->d_x != 0.0 || self->d_z != 0.0;
    self->has_std = self->std_threshold != Py_HUGE_VAL;
    if (read_table(tz, &self->tz, "table_z") < 0)
        return -1;
    if (self->has_std && self->tz.std.obj == NULL) {
        PyErr_SetString(PyExc_ValueError, "table_z: a std threshold needs the std table");
        return -1;
    }
    if (self->angular) {
        if (tv == Py_None) {
            PyErr_SetString(PyExc_ValueError, "table_v: DMP-AL needs the deviation table");
            return -1;
        }
        if (read_table(tv, &self->tv, "table_v") < 0)
            return -1;
    }
    self->max_dz = cl[0];
    self->max_dv = cl[1];
    self->step_z = cl[2];
    self->step_v = cl[3];
    memcpy(self->r, fr, sizeof self->r);
    self->tip = fr[9] != 0.0;
    self->frame_dx = fr[10];
    self->frame_dz = fr[11];
    self->f_scale = fo[0];
    memcpy(self->f0, fo + 1, sizeof self->f0);
    memcpy(self->rz, fo + 4, sizeof self->rz);
    memcpy(self->ry, fo + 7, sizeof self->ry);
    if (!PyTuple_Check(order) || PyTuple_GET_SIZE(order) > 6 || !PyTuple_Check(parts) ||
        PyTuple_GET_SIZE(parts) != PyTuple_GET_SIZE(order) + 2) {
        PyErr_SetString(PyExc_ValueError, "parts must be len(order) + 2 bytes, order <= 6");
        return -1;
    }
    self->n_slots = PyTuple_GET_SIZE(order);
    for (Py_ssize_t i = 0; i < self->n_slots; i++) {
        Py_ssize_t j = PyLong_AsSsize_t(PyTuple_GET_ITEM(order, i));
        if (j == -1 && PyErr_Occurred())
            return -1;
        if (j < 0 || j > 5) {
            PyErr_SetString(PyExc_ValueError, "order names a frame value 0..5");
            return -1;
        }
        self->order[i] = j;
    }
    for (Py_ssize_t i = 0; i < self->n_slots + 2; i++)
        if (!PyBytes_Check(PyTuple_GET_ITEM(parts, i))) {
            PyErr_SetString(PyExc_TypeError, "parts must be bytes");
            return -1;
        }
    self->egm = egm;
    Py_ssize_t room = EGM_SENSOR_ROOM + 24 + self->n_slots * NUMBER_ROOM;
    for (Py_ssize_t i = 0; i < self->n_slots + 2; i++)
        room += PyBytes_GET_SIZE(PyTuple_GET_ITEM(parts, i));
    self->out = PyMem_Malloc((size_t)room);
    if (self->out == NULL) {
        PyErr_NoMemory();
        return -1;
    }
    Py_INCREF(parts);
    self->parts = parts;
    self->relative = relative;
    self->fd = fd;
    self->hold_s = wd[0];
    self->ramp_s = wd[1];
    self->last_answer = PyBytes_FromStringAndSize("", 0);
    if (self->last_answer == NULL)
        return -1;
    Py_INCREF(Py_None);
    self->pending = Py_None;
    policy_reset(self);
    pass_reset(self);
    self->packet_time = 0.0;
    return 0;
}

static void
Cycle_dealloc(Cycle *self)
{
    release_table(&self->tz);
    release_table(&self->tv);
    Py_XDECREF(self->parts);
    Py_XDECREF(self->last_answer);
    Py_XDECREF(self->pending);
    PyMem_Free(self->out);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

/* ----------------------------------------------------------------------- methods */

static int
three_doubles(PyObject *const *args, double out[3])
{
    for (int i = 0; i < 3; i++) {
        out[i] = PyFloat_AsDouble(args[i]);
        if (out[i] == -1.0 && PyErr_Occurred()) {
            if (!PyErr_ExceptionMatches(PyExc_TypeError))
                return -1;
            PyErr_Clear(); /* not a number: the guard's invalid input, as in Python */
            out[i] = Py_NAN;
        }
    }
    return 0;
}

static int
parse_counter(PyObject *value, unsigned long long *out)
{
    *out = PyLong_AsUnsignedLongLong(value);
    return (*out == (unsigned long long)-1 && PyErr_Occurred()) ? -1 : 0;
}

static PyObject *
Cycle_step(Cycle *self, PyObject *const *args, Py_ssize_t nargs)
{
    double v[3];
    if (nargs != 3) {
        PyErr_SetString(PyExc_TypeError, "step(t, fn, ft)");
        return NULL;
    }
    if (three_doubles(args, v) < 0)
        return NULL;
    return correction_tuple(policy_cycle(self, MODE_STEP, v[0], v[1], v[2]));
}

static PyObject *
Cycle_hold(Cycle *self, PyObject *Py_UNUSED(ignored))
{
    return correction_tuple(policy_cycle(self, MODE_HOLD, 0.0, 0.0, 0.0));
}

static PyObject *
Cycle_release(Cycle *self, PyObject *Py_UNUSED(ignored))
{
    return correction_tuple(policy_cycle(self, MODE_RELEASE, 0.0, 0.0, 0.0));
}

static PyObject *
Cycle_reset(Cycle *self, PyObject *Py_UNUSED(ignored))
{
    policy_reset(self);
    PyObject *empty = PyBytes_FromStringAndSize("", 0);
    if (empty == NULL)
        return NULL;
    Py_SETREF(self->last_answer, empty);
    Py_INCREF(Py_None);
    Py_SETREF(self->pending, Py_None);
    pass_reset(self);
    Py_RETURN_NONE;
}

static PyObject *
Cycle_to_frame(Cycle *self, PyObject *const *args, Py_ssize_t nargs)
{
    double v[3], out[6];
    if (nargs != 3) {
        PyErr_SetString(PyExc_TypeError, "to_frame(dz, dv, dx)");
        return NULL;
    }
    for (int i = 0; i < 3; i++) {
        v[i] = PyFloat_AsDouble(args[i]);
        if (v[i] == -1.0 && PyErr_Occurred())
            return NULL;
    }
    to_frame(self, v[0], v[1], v[2], out);
    return Py_BuildValue("(dddddd)", out[0], out[1], out[2], out[3], out[4], out[5]);
}

static PyObject *
Cycle_forces(Cycle *self, PyObject *const *args, Py_ssize_t nargs)
{
    double v[3], fn, ft;
    if (nargs != 3) {
        PyErr_SetString(PyExc_TypeError, "forces(cx, cy, cz)");
        return NULL;
    }
    for (int i = 0; i < 3; i++) {
        v[i] = PyFloat_AsDouble(args[i]);
        if (v[i] == -1.0 && PyErr_Occurred())
            return NULL;
    }
    forces(self, v[0], v[1], v[2], &fn, &ft);
    return Py_BuildValue("(dd)", fn, ft);
}

static PyObject *
Cycle_answer(Cycle *self, PyObject *const *args, Py_ssize_t nargs)
{
    /* answer(mode, counter, packet, t, fn, ft), PassState.answer's signature: packet is
     * EGM's message (its header.tm is echoed), unused for RSI */
    if (nargs != 6) {
        PyErr_SetString(PyExc_TypeError, "answer(mode, counter, packet, t, fn, ft)");
        return NULL;
    }
    long mode = PyLong_AsLong(args[0]);
    if (mode == -1 && PyErr_Occurred())
        return NULL;
    if (mode < MODE_STEP || mode > MODE_RELEASE) {
        PyErr_SetString(PyExc_ValueError, "mode must be 0 (step), 1 (hold) or 2 (release)");
        return NULL;
    }
    unsigned long long counter;
    double v[3];
    if (parse_counter(args[1], &counter) < 0 || three_doubles(args + 3, v) < 0)
        return NULL;
    uint32_t tm = 0;
    if (self->egm) { /* packet.header.tm */
        PyObject *head = PyObject_GetAttrString(args[2], "header");
        PyObject *value = head == NULL ? NULL : PyObject_GetAttrString(head, "tm");
        Py_XDECREF(head);
        if (value == NULL)
            return NULL;
        tm = (uint32_t)PyLong_AsUnsignedLongLongMask(value);
        Py_DECREF(value);
        if (PyErr_Occurred())
            return NULL;
    }
    if (render_answer(self, (int)mode, counter, tm, v[0], v[1], v[2]) < 0)
        return NULL;
    return PyBytes_FromStringAndSize(self->out, self->out_len);
}

static long long
monotonic_ns(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts); /* time.perf_counter_ns's clock on Linux */
    return (long long)ts.tv_sec * 1000000000LL + ts.tv_nsec;
}

static uint32_t
be32(const unsigned char *p)
{
    return ((uint32_t)p[0] << 24) | ((uint32_t)p[1] << 16) | ((uint32_t)p[2] << 8) | (uint32_t)p[3];
}

/* netft.record_fault: 1 if the record is not a force (a status bit, a sequence not ahead of
 * the last valid one, a count at the int32 rails) */
static int
record_fault(const Cycle *c, const unsigned char *record)
{
    if (be32(record + 8) != 0)
        return 1;
    if (c->has_rdt_seq) {
        uint32_t ahead = be32(record) - c->rdt_seq;
        if (!(ahead > 0 && ahead < 0x80000000u))
            return 1;
    }
    for (int i = 0; i < 6; i++) {
        int32_t v = (int32_t)be32(record + 12 + 4 * i);
        if (v == INT32_MIN || v == INT32_MAX)
            return 1;
    }
    return 0;
}

/* cycle.counter_verdict for a packet that continues the sequence with nothing pending:
 * 1 and *t (the law's time, s), the state advanced; 0: any other verdict (nothing changed,
 * the Python serve decides) */
static int
continues(Cycle *c, unsigned long long counter, uint32_t tm, double arrival, double *t)
{
    unsigned long long ahead;
    if (c->egm) {
        uint32_t d = (uint32_t)counter - (uint32_t)c->last_counter;
        if (d == 0 || d >= 0x80000000u || (uint32_t)(tm - c->last_tm) >= 0x80000000u)
            return 0;
        ahead = d;
    }
    else {
        /* counters past 2**63 (never reached by a controller's ms clock) go to Python */
        if (counter >> 63 || c->last_counter >> 63 || counter <= c->last_counter)
            return 0;
        ahead = counter - c->last_counter;
    }
    if (ahead % c->step != 0)
        return 0;
    unsigned long long steps = ahead / c->step;
    double period = c->period;
    double cycles = floor((arrival - c->last_arrival) / period + 0.5);
    if ((double)steps > 2.0 * fmax(cycles, 1.0) + c->jump_slack)
        return 0; /* a jump */
    double n = fmin(cycles, (double)steps);
    if (n < 1.0)
        n = 1.0;
    double dt = c->dt_config;
    *t = c->law_t + n * (fabs(period - dt) <= 0.05 * dt ? dt : period);
    if (steps == 1) {
        double interval = arrival - c->last_arrival;
        if (0.5 * period < interval && interval < 1.5 * period)
            c->period = period + (interval - period) * c->period_gain;
    }
    c->last_counter = counter;
    c->last_arrival = arrival;
    c->law_t = *t;
    c->last_tm = tm;
    return 1;
}

/* The bridge's serve for the common cycle, receive to send: a canonical packet from the
 * controller that continues its counter (nothing pending), a sensor in order and nothing
 * foreign, malformed or faulty from it. Then the record (if any) is taken, the watchdog
 * picks step / hold / release, the answer is sent to the controller, and *row is (counter,
 * t, fn, ft, mode, n_ok, answer_us, wire_us, lost): answer_us from t_read (ns) to the
 * send, wire_us from the packet's arrival, lost 1 if the previous answer left after it.
 * 1: served; 0: not the common cycle, nothing changed (the Python serve decides);
 * -1: exception set. */
static int
serve_common(Cycle *self, const unsigned char *data, Py_ssize_t len, unsigned long long source,
             double arrival, const unsigned char *record, double ft_arrival, long n_ok,
             long n_foreign, long n_wrong, long long t_read, PyObject **row)
{
    unsigned long long ipoc;
    uint32_t seqno = 0, tm = 0;
    if (self->fd < 0 || !self->has_controller || !self->has_last_counter ||
        self->pending != Py_None || !self->sensor_ok || source != self->controller ||
        n_foreign != 0 || n_wrong != 0)
        return 0;
    if (record != NULL && record_fault(self, record))
        return 0;
    if (self->egm) {
        if (!lfd_scan_egm(data, len, &seqno, &tm))
            return 0;
        ipoc = seqno;
    }
    else if (!lfd_scan_ipoc(data, len, &ipoc))
        return 0;
    double t;
    if (!continues(self, ipoc, tm, arrival, &t))
        return 0;

    /* served here from now on: the state changes */
    int lost = arrival < self->last_sent;
    self->packet_time = arrival;
    if (record != NULL) {
        double counts[3];
        for (int i = 0; i < 3; i++) /* netft._FORCE_COUNTS: >12xiii */
            counts[i] = (double)(int32_t)be32(record + 12 + 4 * i);
        forces(self, counts[0], counts[1], counts[2], &self->fn, &self->ft);
        self->ft_time = ft_arrival;
        self->rdt_seq = be32(record);
        self->has_rdt_seq = 1;
    }
    double age = self->packet_time - self->ft_time;
    int mode = age > self->ramp_s ? MODE_RELEASE : (age > self->hold_s ? MODE_HOLD : MODE_STEP);
    if (render_answer(self, mode, ipoc, tm, t, self->fn, self->ft) < 0)
        return -1;
    struct sockaddr_in to;
    memset(&to, 0, sizeof to);
    to.sin_family = AF_INET;
    to.sin_addr.s_addr = htonl((uint32_t)(self->controller >> 16));
    to.sin_port = htons((uint16_t)(self->controller & 0xFFFF));
    /* when the answer leaves: read just before the send (a preemption after it would
     * make it look later than it was; bridge.py's send does the same) */
    self->last_sent = (double)monotonic_ns() * 1e-9;
    /* an error is the controller gone: the watchdog ends the pass, as in Python */
    (void)sendto(self->fd, self->out, (size_t)self->out_len, MSG_DONTWAIT,
                 (struct sockaddr *)&to, sizeof to);
    double answer_us = (double)(monotonic_ns() - t_read) / 1000.0;
    double wire_us = (self->last_sent - arrival) * 1e6;
    /* after the send: what a repeated counter is answered with */
    PyObject *bytes = PyBytes_FromStringAndSize(self->out, self->out_len);
    if (bytes == NULL)
        return -1;
    Py_SETREF(self->last_answer, bytes);
    *row = Py_BuildValue("(Kdddilddi)", ipoc, t, self->fn, self->ft, mode, n_ok, answer_us,
                         wire_us, lost);
    return *row == NULL ? -1 : 1;
}

/* fast(got): serve_common for wire.cycle_reader's tuple (data, source_key, arrival_s,
 * newest, ft_arrival_s, n_ok, n_foreign, n_wrong): the row, or None. */
static PyObject *
Cycle_fast(Cycle *self, PyObject *got)
{
    long long t_read = monotonic_ns();
    if (!PyTuple_Check(got) || PyTuple_GET_SIZE(got) != 8)
        Py_RETURN_NONE;
    PyObject *data = PyTuple_GET_ITEM(got, 0), *newest = PyTuple_GET_ITEM(got, 3);
    if (!PyBytes_Check(data) || !PyLong_Check(PyTuple_GET_ITEM(got, 1)) ||
        !PyFloat_Check(PyTuple_GET_ITEM(got, 2)) || !PyFloat_Check(PyTuple_GET_ITEM(got, 4)))
        Py_RETURN_NONE;
    if (newest != Py_None && (!PyBytes_Check(newest) || PyBytes_GET_SIZE(newest) != RECORD_SIZE))
        Py_RETURN_NONE;
    unsigned long long source = PyLong_AsUnsignedLongLong(PyTuple_GET_ITEM(got, 1));
    long n_ok = PyLong_AsLong(PyTuple_GET_ITEM(got, 5));
    long n_foreign = PyLong_AsLong(PyTuple_GET_ITEM(got, 6));
    long n_wrong = PyLong_AsLong(PyTuple_GET_ITEM(got, 7));
    if (PyErr_Occurred()) {
        PyErr_Clear();
        Py_RETURN_NONE;
    }
    PyObject *row = NULL;
    int served = serve_common(
        self, (const unsigned char *)PyBytes_AS_STRING(data), PyBytes_GET_SIZE(data), source,
        PyFloat_AS_DOUBLE(PyTuple_GET_ITEM(got, 2)),
        newest == Py_None ? NULL : (const unsigned char *)PyBytes_AS_STRING(newest),
        PyFloat_AS_DOUBLE(PyTuple_GET_ITEM(got, 4)), n_ok, n_foreign, n_wrong, t_read, &row);
    if (served < 0)
        return NULL;
    if (served == 0)
        Py_RETURN_NONE;
    return row;
}

/* serve_next(timeout_s, ft_fd, ft_key): wire.recv_cycle and fast in one call, so nothing
 * between the packet's arrival and the answer runs in the interpreter. */
static PyObject *
Cycle_serve_next(Cycle *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 3) {
        PyErr_SetString(PyExc_TypeError, "serve_next(timeout_s, ft_fd, ft_key)");
        return NULL;
    }
    double timeout_s = PyFloat_AsDouble(args[0]);
    long ft_fd = PyLong_AsLong(args[1]);
    unsigned long long ft_key = PyLong_AsUnsignedLongLong(args[2]);
    if (PyErr_Occurred())
        return NULL;
    if (self->fd < 0 || ft_fd < 0 || ft_fd > INT_MAX) {
        PyErr_SetString(PyExc_ValueError, "serve_next needs the controller and F/T sockets");
        return NULL;
    }
    unsigned char buf[65536];
    datagram got;
    int status = lfd_wait_and_read(self->fd, timeout_s, buf, sizeof buf, &got);
    if (status < 0)
        return NULL;
    if (status == 0)
        Py_RETURN_NONE;
    drained d;
    lfd_drain((int)ft_fd, ft_key, RECORD_SIZE, &d);
    long long t_read = monotonic_ns();
    PyObject *row = NULL;
    int served = serve_common(self, buf, got.n, got.key, got.arrived,
                              d.n_ok ? d.newest : NULL, d.arrived, d.n_ok, d.n_foreign,
                              d.n_wrong, t_read, &row);
    if (served < 0)
        return NULL;
    if (served == 1) { /* the packet too, for the bookkeeping after the answer */
        PyObject *packet = PyBytes_FromStringAndSize((const char *)buf, got.n);
        if (packet == NULL) {
            Py_DECREF(row);
            return NULL;
        }
        PyObject *out = PyTuple_Pack(2, row, packet);
        Py_DECREF(row);
        Py_DECREF(packet);
        return out;
    }
    if (d.n_ok == 0)
        return Py_BuildValue("(O(y#KdOdlll))", Py_None, (const char *)buf, got.n, got.key,
                             got.arrived, Py_None, d.arrived, 0L, d.n_foreign, d.n_wrong);
    return Py_BuildValue("(O(y#Kdy#dlll))", Py_None, (const char *)buf, got.n, got.key,
                         got.arrived, (const char *)d.newest, (Py_ssize_t)RECORD_SIZE,
                         d.arrived, d.n_ok, d.n_foreign, d.n_wrong);
}

static PyMethodDef Cycle_methods[] = {
    {"step", (PyCFunction)(void (*)(void))Cycle_step, METH_FASTCALL,
     "step(t, fn, ft) -> (dz, dv, dx, flags): Policy.step_values, compiled."},
    {"hold", (PyCFunction)Cycle_hold, METH_NOARGS, "hold() -> correction: Policy.hold."},
    {"release", (PyCFunction)Cycle_release, METH_NOARGS,
     "release() -> correction: Policy.release."},
    {"reset", (PyCFunction)Cycle_reset, METH_NOARGS,
     "reset(): Policy.reset, and the pass's state forgotten (no controller yet)."},
    {"to_frame", (PyCFunction)(void (*)(void))Cycle_to_frame, METH_FASTCALL,
     "to_frame(dz, dv, dx) -> (X, Y, Z, A, B, C): CorrectionFrame.to_frame."},
    {"forces", (PyCFunction)(void (*)(void))Cycle_forces, METH_FASTCALL,
     "forces(cx, cy, cz) -> (fn, ft): WrenchToForces.of_counts(counts_per_force)."},
    {"answer", (PyCFunction)(void (*)(void))Cycle_answer, METH_FASTCALL,
     "answer(mode, counter, packet, t, fn, ft) -> bytes: PassState.answer."},
    {"fast", (PyCFunction)Cycle_fast, METH_O,
     "fast(got) -> (counter, t, fn, ft, mode, n_ok, answer_us, wire_us, lost) or None: the "
     "common cycle "
     "of wire.cycle_reader's reads, served (None: not the common cycle, nothing changed)."},
    {"serve_next", (PyCFunction)(void (*)(void))Cycle_serve_next, METH_FASTCALL,
     "serve_next(timeout_s, ft_fd, ft_key) -> None | (row, data) | (None, got): wait for "
     "the controller's packet, drain the F/T socket, and serve the common cycle (row as "
     "fast's); got (as wire.recv_cycle's) when it is not the common cycle; None on timeout."},
    {NULL, NULL, 0, NULL},
};

/* ---------------------------------------------------------------------- attributes */

static PyObject *
get_counter(int has, unsigned long long value)
{
    if (!has)
        Py_RETURN_NONE;
    return PyLong_FromUnsignedLongLong(value);
}

static int
set_counter(PyObject *value, int *has, unsigned long long *out, const char *name)
{
    if (value == NULL) {
        PyErr_Format(PyExc_AttributeError, "%s cannot be deleted", name);
        return -1;
    }
    if (value == Py_None) {
        *has = 0;
        return 0;
    }
    if (parse_counter(value, out) < 0)
        return -1;
    *has = 1;
    return 0;
}

static PyObject *
get_controller(Cycle *self, void *Py_UNUSED(c))
{
    return get_counter(self->has_controller, self->controller);
}

static int
set_controller(Cycle *self, PyObject *value, void *Py_UNUSED(c))
{
    return set_counter(value, &self->has_controller, &self->controller, "controller");
}


static PyObject *
get_last_counter(Cycle *self, void *Py_UNUSED(c))
{
    return get_counter(self->has_last_counter, self->last_counter);
}

static int
set_last_counter(Cycle *self, PyObject *value, void *Py_UNUSED(c))
{
    return set_counter(value, &self->has_last_counter, &self->last_counter, "last_counter");
}

static PyObject *
get_rdt_seq(Cycle *self, void *Py_UNUSED(c))
{
    return get_counter(self->has_rdt_seq, self->rdt_seq);
}

static int
set_rdt_seq(Cycle *self, PyObject *value, void *Py_UNUSED(c))
{
    unsigned long long v = 0;
    if (set_counter(value, &self->has_rdt_seq, &v, "rdt_seq") < 0)
        return -1;
    self->rdt_seq = (uint32_t)v;
    return 0;
}

static PyObject *
get_last_tm(Cycle *self, void *Py_UNUSED(c))
{
    return PyLong_FromUnsignedLong(self->last_tm);
}

static int
set_last_tm(Cycle *self, PyObject *value, void *Py_UNUSED(c))
{
    if (value == NULL) {
        PyErr_SetString(PyExc_AttributeError, "last_tm cannot be deleted");
        return -1;
    }
    unsigned long long v;
    if (parse_counter(value, &v) < 0)
        return -1;
    self->last_tm = (uint32_t)v;
    return 0;
}

static PyObject *
get_pending(Cycle *self, void *Py_UNUSED(c))
{
    Py_INCREF(self->pending);
    return self->pending;
}

static int
set_pending(Cycle *self, PyObject *value, void *Py_UNUSED(c))
{
    if (value == NULL || (value != Py_None && !PyTuple_Check(value))) {
        PyErr_SetString(PyExc_TypeError, "pending must be None or a tuple");
        return -1;
    }
    Py_INCREF(value);
    Py_SETREF(self->pending, value);
    return 0;
}

static PyObject *
get_sensor_ok(Cycle *self, void *Py_UNUSED(c))
{
    return PyBool_FromLong(self->sensor_ok);
}

static int
set_sensor_ok(Cycle *self, PyObject *value, void *Py_UNUSED(c))
{
    int v = value == NULL ? -1 : PyObject_IsTrue(value);
    if (v < 0) {
        if (!PyErr_Occurred())
            PyErr_SetString(PyExc_AttributeError, "sensor_ok cannot be deleted");
        return -1;
    }
    self->sensor_ok = v;
    return 0;
}

static PyObject *
get_last_answer(Cycle *self, void *Py_UNUSED(c))
{
    Py_INCREF(self->last_answer);
    return self->last_answer;
}

static int
set_last_answer(Cycle *self, PyObject *value, void *Py_UNUSED(c))
{
    if (value == NULL || !PyBytes_Check(value)) {
        PyErr_SetString(PyExc_TypeError, "last_answer must be bytes");
        return -1;
    }
    Py_INCREF(value);
    Py_SETREF(self->last_answer, value);
    return 0;
}

static PyObject *
get_correction(Cycle *self, void *Py_UNUSED(c))
{
    return correction_tuple(self->answered);
}

static PyObject *
get_state(Cycle *self, void *Py_UNUSED(c))
{
    return Py_BuildValue("(dd)", self->z0, self->v);
}

static PyGetSetDef Cycle_getset[] = {
    {"controller", (getter)get_controller, (setter)set_controller,
     "address_key of the controller (None until its first well-formed packet)", NULL},
    {"last_counter", (getter)get_last_counter, (setter)set_last_counter,
     "counter of the last stepped packet", NULL},
    {"last_tm", (getter)get_last_tm, (setter)set_last_tm,
     "EGM: header.tm (ms) of the last stepped packet", NULL},
    {"rdt_seq", (getter)get_rdt_seq, (setter)set_rdt_seq,
     "rdt_sequence of the last valid record (None: the next is taken)", NULL},
    {"pending", (getter)get_pending, (setter)set_pending,
     "(counter, arrival, tm) of a packet that broke the sequence, or None", NULL},
    {"sensor_ok", (getter)get_sensor_ok, (setter)set_sensor_ok,
     "False from an invalid sensor record until the next valid one", NULL},
    {"last_answer", (getter)get_last_answer, (setter)set_last_answer, "bytes sent last",
     NULL},
    {"correction", (getter)get_correction, NULL,
     "the correction answered last (dz mm, dv deg, dx mm, flags)", NULL},
    {"state", (getter)get_state, NULL, "the law's states (z0 mm, v deg)", NULL},
    {NULL, NULL, NULL, NULL, NULL},
};

static PyMemberDef Cycle_members[] = {
    {"fn", T_DOUBLE, offsetof(Cycle, fn), 0, "normal force now (N)"},
    {"ft", T_DOUBLE, offsetof(Cycle, ft), 0, "tangential force now (N)"},
    {"ft_time", T_DOUBLE, offsetof(Cycle, ft_time), 0, "monotonic s the force came"},
    {"packet_time", T_DOUBLE, offsetof(Cycle, packet_time), 0,
     "monotonic s the controller's packet came"},
    {"last_arrival", T_DOUBLE, offsetof(Cycle, last_arrival), 0,
     "monotonic s the last stepped packet came"},
    {"law_t", T_DOUBLE, offsetof(Cycle, law_t), 0, "the law's time at the last stepped packet (s)"},
    {"period", T_DOUBLE, offsetof(Cycle, period), 0, "the measured packet period (s)"},
    {"last_sent", T_DOUBLE, offsetof(Cycle, last_sent), 0, "monotonic s the last answer left"},
    {NULL, 0, 0, 0, NULL},
};

static PyTypeObject CycleType = {
    PyVarObject_HEAD_INIT(NULL, 0).tp_name = "lfd_deburr.cell._wire.Cycle",
    .tp_basicsize = sizeof(Cycle),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "The bridge's common cycle, compiled (lfd_deburr.cell.cycle builds it).",
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)Cycle_init,
    .tp_dealloc = (destructor)Cycle_dealloc,
    .tp_methods = Cycle_methods,
    .tp_getset = Cycle_getset,
    .tp_members = Cycle_members,
};

int
lfd_add_cycle_type(PyObject *module)
{
    if (PyType_Ready(&CycleType) < 0)
        return -1;
    Py_INCREF(&CycleType);
    if (PyModule_AddObject(module, "Cycle", (PyObject *)&CycleType) < 0) {
        Py_DECREF(&CycleType);
        return -1;
    }
    return 0;
}
