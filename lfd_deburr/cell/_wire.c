/* The bridge's per-packet wire work, compiled: receive with the kernel's arrival stamp,
 * drain the F/T socket to its newest record, recognise a canonical RSI <Rob> packet, render
 * the <Sen> answer. Nothing here decides anything: every rule (which packet is valid,
 * what a record means, which correction is sent) stays in Python, and lfd_deburr/cell/wire.py
 * holds the pure-Python twin of each function, which the tests keep equal to this one.
 *
 * Untrusted input: scan_rob reads only inside [data, data + len), accepts a strict ASCII
 * subset of XML (no DTD, entities, comments, CDATA, PIs, non-ASCII, CR, grandchildren) and
 * returns None for anything else, so the general parser (expat, rsi.parse_rob) decides.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <arpa/inet.h>
#include <errno.h>
#include <limits.h>
#include <math.h>
#include <netinet/in.h>
#include <poll.h>
#include <stdio.h>
#include <string.h>
#include <sys/mman.h>
#include <sys/socket.h>
#include <time.h>

#include "_wire.h"

#define MAX_PACKET 8192  /* = rsi.MAX_PACKET */
#define MAX_ATTRS 32     /* per element; more: not canonical */
#define MAX_TAGS 8       /* captured SEND tags */

/* ---------------------------------------------------------------- clocks and addresses */

/* a file descriptor argument: -1 with an exception set when it is not one */
static int
as_fd(PyObject *value)
{
    long fd = PyLong_AsLong(value);
    if (fd == -1 && PyErr_Occurred())
        return -1;
    if (fd < 0 || fd > INT_MAX) {
        PyErr_SetString(PyExc_ValueError, "not a file descriptor");
        return -1;
    }
    return (int)fd;
}

static double
monotonic_s(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec + (double)ts.tv_nsec * 1e-9;
}

/* The monotonic time a datagram arrived: the kernel's SO_TIMESTAMPNS stamp is wall-clock,
 * so its age is carried onto the monotonic clock (a negative age, a clock step, counts as
 * 0); now without a stamp. Same rule as wire.arrival_from_stamp. */
static double
arrival_s(struct msghdr *msg)
{
    double now = monotonic_s();
#ifdef SO_TIMESTAMPNS
    struct cmsghdr *c;
    for (c = CMSG_FIRSTHDR(msg); c != NULL; c = CMSG_NXTHDR(msg, c)) {
        if (c->cmsg_level == SOL_SOCKET && c->cmsg_type == SO_TIMESTAMPNS &&
            c->cmsg_len >= CMSG_LEN(sizeof(struct timespec))) {
            struct timespec stamp, wall;
            memcpy(&stamp, CMSG_DATA(c), sizeof stamp);
            clock_gettime(CLOCK_REALTIME, &wall);
            double age = ((double)wall.tv_sec + (double)wall.tv_nsec * 1e-9) -
                         ((double)stamp.tv_sec + (double)stamp.tv_nsec * 1e-9);
            return now - (age > 0.0 ? age : 0.0);
        }
    }
#else
    (void)msg;
#endif
    return now;
}

/* An IPv4 source as one integer (address << 16 | port): compared every packet, so no
 * string is built for it (wire.address_key is the same for a (host, port) tuple). */
static unsigned long long
address_key(const struct sockaddr_in *a)
{
    return ((unsigned long long)ntohl(a->sin_addr.s_addr) << 16) | ntohs(a->sin_port);
}

/* ----------------------------------------------------------- reading a controller packet */

#define CONTROL_ROOM (CMSG_SPACE(sizeof(struct timespec)) + 64)

/* Wait up to timeout_s for one datagram on fd (GIL released) and read it into buf.
 * 1: read; 0: timeout or a transient error; -1: exception set. */
int
lfd_wait_and_read(int fd, double timeout_s, unsigned char *buf, Py_ssize_t bufsize, datagram *out)
{
    int timeout_ms = timeout_s <= 0.0 ? 0 : (int)(timeout_s * 1000.0 + 0.999);
    char control[CONTROL_ROOM];
    struct sockaddr_in source;
    struct iovec iov = {buf, (size_t)bufsize};
    struct msghdr msg;
    int ready;
    struct pollfd pfd = {fd, POLLIN, 0};

    Py_BEGIN_ALLOW_THREADS
    ready = poll(&pfd, 1, timeout_ms);
    Py_END_ALLOW_THREADS
    if (ready < 0) {
        if (errno == EINTR)
            return PyErr_CheckSignals() < 0 ? -1 : 0;
        PyErr_SetFromErrno(PyExc_OSError);
        return -1;
    }
    if (ready == 0)
        return 0;
    memset(&msg, 0, sizeof msg);
    msg.msg_name = &source;
    msg.msg_namelen = sizeof source;
    msg.msg_iov = &iov;
    msg.msg_iovlen = 1;
    msg.msg_control = control;
    msg.msg_controllen = sizeof control;
    out->n = recvmsg(fd, &msg, MSG_DONTWAIT);
    if (out->n < 0) {
        if (errno == EAGAIN || errno == EWOULDBLOCK || errno == EINTR ||
            errno == ECONNREFUSED)
            return 0;
        PyErr_SetFromErrno(PyExc_OSError);
        return -1;
    }
    if (msg.msg_namelen < sizeof source || source.sin_family != AF_INET)
        return 0;
    out->key = address_key(&source);
    out->arrived = arrival_s(&msg);
    return 1;
}

/* ------------------------------------------------------------ draining the F/T socket */

#define DRAIN_BATCH 16
#define DRAIN_ROOM 2048

/* Read every datagram waiting on fd without waiting, a batch per system call (recvmmsg);
 * keep the newest of exactly `size` bytes from `want`. */
void
lfd_drain(int fd, unsigned long long want, Py_ssize_t size, drained *d)
{
    static unsigned char bufs[DRAIN_BATCH][DRAIN_ROOM]; /* under the GIL: one caller at a time */
    char controls[DRAIN_BATCH][CONTROL_ROOM];
    struct sockaddr_in sources[DRAIN_BATCH];
    struct iovec iovs[DRAIN_BATCH];
    struct mmsghdr msgs[DRAIN_BATCH];
    d->arrived = -Py_HUGE_VAL;
    d->n_ok = d->n_foreign = d->n_wrong = 0;
    for (;;) {
        memset(msgs, 0, sizeof msgs);
        for (int i = 0; i < DRAIN_BATCH; i++) {
            iovs[i].iov_base = bufs[i];
            iovs[i].iov_len = DRAIN_ROOM;
            msgs[i].msg_hdr.msg_name = &sources[i];
            msgs[i].msg_hdr.msg_namelen = sizeof sources[i];
            msgs[i].msg_hdr.msg_iov = &iovs[i];
            msgs[i].msg_hdr.msg_iovlen = 1;
            msgs[i].msg_hdr.msg_control = controls[i];
            msgs[i].msg_hdr.msg_controllen = CONTROL_ROOM;
        }
        int got = recvmmsg(fd, msgs, DRAIN_BATCH, MSG_DONTWAIT, NULL);
        if (got < 0) {
            if (errno == EINTR)
                continue;
            return; /* EAGAIN: drained; ECONNREFUSED & co: the sensor is down */
        }
        int newest = -1;
        for (int i = 0; i < got; i++) {
            struct msghdr *m = &msgs[i].msg_hdr;
            if (m->msg_namelen < sizeof sources[i] || sources[i].sin_family != AF_INET ||
                address_key(&sources[i]) != want)
                d->n_foreign++;
            else if ((Py_ssize_t)msgs[i].msg_len != size || (m->msg_flags & MSG_TRUNC))
                d->n_wrong++;
            else {
                newest = i;
                d->n_ok++;
            }
        }
        if (newest >= 0) {
            memcpy(d->newest, bufs[newest], (size_t)size);
            d->arrived = arrival_s(&msgs[newest].msg_hdr);
        }
        if (got < DRAIN_BATCH)
            return;
    }
}

/* --------------------------------------------------------------------- the functions */

static int
read_size(PyObject *value, Py_ssize_t most, const char *what, Py_ssize_t *out)
{
    *out = PyLong_AsSsize_t(value);
    if (*out == -1 && PyErr_Occurred())
        return -1;
    if (*out <= 0 || *out > most) {
        PyErr_Format(PyExc_ValueError, "%s must be 1..%zd", what, most);
        return -1;
    }
    return 0;
}

PyDoc_STRVAR(drain_newest_doc,
"drain_newest(fd, source_key, size) -> (newest, arrival_s, n_ok, n_foreign, n_wrong_size)\n\n"
"Read every datagram waiting on the IPv4 UDP socket fd (never waits; a batch per system\n"
"call). A datagram from another source than source_key is counted as foreign, one of\n"
"another length than size as wrong size; newest is the last of exactly size bytes from the\n"
"source (None if none) and arrival_s its arrival on the monotonic clock (s; -inf if none).");

static PyObject *
drained_tuple(const drained *d, Py_ssize_t size)
{
    if (d->n_ok == 0)
        return Py_BuildValue("(Odlll)", Py_None, d->arrived, 0L, d->n_foreign, d->n_wrong);
    return Py_BuildValue("(y#dlll)", (const char *)d->newest, size, d->arrived, d->n_ok,
                         d->n_foreign, d->n_wrong);
}

static PyObject *
drain_newest(PyObject *Py_UNUSED(self), PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 3) {
        PyErr_SetString(PyExc_TypeError, "drain_newest(fd, source_key, size)");
        return NULL;
    }
    int fd = as_fd(args[0]);
    if (fd < 0)
        return NULL;
    unsigned long long want = PyLong_AsUnsignedLongLong(args[1]);
    Py_ssize_t size;
    if ((want == (unsigned long long)-1 && PyErr_Occurred()) ||
        read_size(args[2], 1024, "size", &size) < 0)
        return NULL;
    drained d;
    lfd_drain(fd, want, size, &d);
    return drained_tuple(&d, size);
}

PyDoc_STRVAR(recv_cycle_doc,
"recv_cycle(fd, timeout_s, bufsize, ft_fd, ft_key, ft_size)\n"
"    -> (data, source_key, arrival_s, newest, ft_arrival_s, n_ok, n_foreign, n_wrong) or None\n\n"
"One cycle's reads in one call. Wait up to timeout_s (s) for one datagram on the IPv4 UDP\n"
"socket fd (GIL released) and read it: its bytes, its source as address_key, its arrival\n"
"on the monotonic clock (s); None on timeout or a transient error (EINTR without a pending\n"
"signal, ECONNREFUSED). When a packet came, then drain_newest(ft_fd, ft_key, ft_size)\n"
"(ft_fd < 0: no F/T socket, nothing drained).");

static PyObject *
recv_cycle(PyObject *Py_UNUSED(self), PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 6) {
        PyErr_SetString(PyExc_TypeError,
                        "recv_cycle(fd, timeout_s, bufsize, ft_fd, ft_key, ft_size)");
        return NULL;
    }
    int fd = as_fd(args[0]);
    if (fd < 0)
        return NULL;
    double timeout_s = PyFloat_AsDouble(args[1]);
    Py_ssize_t bufsize, ft_size;
    long ft_fd = PyLong_AsLong(args[3]);
    unsigned long long ft_key = PyLong_AsUnsignedLongLong(args[4]);
    if (PyErr_Occurred() || read_size(args[2], 65536, "bufsize", &bufsize) < 0 ||
        read_size(args[5], 1024, "ft_size", &ft_size) < 0)
        return NULL;
    if (ft_fd > INT_MAX) {
        PyErr_SetString(PyExc_ValueError, "ft_fd: not a file descriptor");
        return NULL;
    }
    unsigned char buf[65536];
    datagram got;
    int status = lfd_wait_and_read(fd, timeout_s, buf, bufsize, &got);
    if (status < 0)
        return NULL;
    if (status == 0)
        Py_RETURN_NONE;
    drained d;
    if (ft_fd >= 0)
        lfd_drain((int)ft_fd, ft_key, ft_size, &d);
    else {
        d.arrived = -Py_HUGE_VAL;
        d.n_ok = d.n_foreign = d.n_wrong = 0;
    }
    if (d.n_ok == 0)
        return Py_BuildValue("(y#KdOdlll)", (const char *)buf, got.n, got.key, got.arrived,
                             Py_None, d.arrived, 0L, d.n_foreign, d.n_wrong);
    return Py_BuildValue("(y#Kdy#dlll)", (const char *)buf, got.n, got.key, got.arrived,
                         (const char *)d.newest, ft_size, d.arrived, d.n_ok, d.n_foreign,
                         d.n_wrong);
}

/* ----------------------------------------------------------------- scan_rob(data, tags) */

typedef struct {
    const unsigned char *s;
    Py_ssize_t n;
} span;

static int
is_ws(unsigned char c)
{
    return c == ' ' || c == '\t' || c == '\n';
}

static int
is_name_start(unsigned char c)
{
    return (c >= 'A' && c <= 'Z') || (c >= 'a' && c <= 'z') || c == '_';
}

static int
is_name_char(unsigned char c)
{
    return is_name_start(c) || (c >= '0' && c <= '9') || c == '.' || c == '-';
}

static int
span_eq(span a, const char *s, Py_ssize_t n)
{
    return a.n == n && memcmp(a.s, s, (size_t)n) == 0;
}

static int
span_same(span a, span b)
{
    return a.n == b.n && memcmp(a.s, b.s, (size_t)a.n) == 0;
}

typedef struct {
    const unsigned char *p, *end;
} cursor;

static void
skip_ws(cursor *c)
{
    while (c->p < c->end && is_ws(*c->p))
        c->p++;
}

/* a name at the cursor (ASCII subset of XML's); 0 if there is none */
static int
read_name(cursor *c, span *out)
{
    if (c->p >= c->end || !is_name_start(*c->p))
        return 0;
    out->s = c->p;
    while (c->p < c->end && is_name_char(*c->p))
        c->p++;
    out->n = c->p - out->s;
    return 1;
}

/* attributes up to '>' or '/>' (not consumed); 0 when not canonical */
static int
read_attrs(cursor *c, span *names, span *values, int *count)
{
    int n = 0;
    for (;;) {
        const unsigned char *before = c->p;
        skip_ws(c);
        if (c->p >= c->end)
            return 0;
        if (*c->p == '>' || *c->p == '/')
            break;
        if (c->p == before || n >= MAX_ATTRS) /* XML needs white space before a name */
            return 0;
        if (!read_name(c, &names[n]))
            return 0;
        skip_ws(c);
        if (c->p >= c->end || *c->p != '=')
            return 0;
        c->p++;
        skip_ws(c);
        if (c->p >= c->end || (*c->p != '"' && *c->p != '\''))
            return 0;
        unsigned char quote = *c->p++;
        values[n].s = c->p;
        while (c->p < c->end && *c->p != quote) {
            /* '<' is an error, '&' a reference, TAB/LF are normalised: the parser decides */
            if (*c->p == '<' || *c->p == '&' || *c->p == '\t' || *c->p == '\n')
                return 0;
            c->p++;
        }
        if (c->p >= c->end)
            return 0;
        values[n].n = c->p - values[n].s;
        c->p++;
        for (int i = 0; i < n; i++) /* a repeated attribute is an error */
            if (span_same(names[i], names[n]))
                return 0;
        n++;
    }
    *count = n;
    return 1;
}

/* character data up to the next '<' (not consumed); 0 on a reference or "]]>" */
static int
read_text(cursor *c, span *out)
{
    out->s = c->p;
    while (c->p < c->end && *c->p != '<') {
        if (*c->p == '&' || *c->p == ']')
            return 0;
        c->p++;
    }
    out->n = c->p - out->s;
    return 1;
}

static span
strip(span s)
{
    while (s.n > 0 && is_ws(s.s[0])) {
        s.s++;
        s.n--;
    }
    while (s.n > 0 && is_ws(s.s[s.n - 1]))
        s.n--;
    return s;
}

/* '</' name ws? '>' for the element `name` */
static int
read_end_tag(cursor *c, span name)
{
    span got;
    if (c->end - c->p < 2 || c->p[0] != '<' || c->p[1] != '/')
        return 0;
    c->p += 2;
    if (!read_name(c, &got) || !span_same(got, name))
        return 0;
    skip_ws(c);
    if (c->p >= c->end || *c->p != '>')
        return 0;
    c->p++;
    return 1;
}

/* A wanted SEND tag: element, and attribute (n == 0: the element's text). */
typedef struct {
    span element, attr;
    span value;
    int found;
} wanted;

/* The recogniser's core: 1 and the packet's IPOC in *ipoc_out when data[0:len] is a
 * canonical <Rob> packet (each of the n_tags wanted tags then records whether and where it
 * was found), 0 when it is not (the general parser decides). Reads only inside the data. */
static int
scan_packet(const unsigned char *data, Py_ssize_t len, wanted *want, Py_ssize_t n_tags,
            unsigned long long *ipoc_out)
{
    if (len > MAX_PACKET)
        return 0;
    for (Py_ssize_t i = 0; i < len; i++) { /* printable ASCII, TAB and LF only */
        unsigned char ch = data[i];
        if ((ch < 0x20 && ch != '\t' && ch != '\n') || ch > 0x7e)
            return 0;
    }
    cursor c = {data, data + len};
    span root, name, text;
    span names[MAX_ATTRS], values[MAX_ATTRS];
    int n_attrs;
    int have_ipoc = 0;
    unsigned long long ipoc = 0;

    skip_ws(&c);
    if (c.p >= c.end || *c.p != '<')
        return 0;
    c.p++;
    if (!read_name(&c, &root) || !span_eq(root, "Rob", 3))
        return 0;
    if (!read_attrs(&c, names, values, &n_attrs) || *c.p != '>')
        return 0;
    c.p++;
    for (;;) {
        if (!read_text(&c, &text) || c.end - c.p < 2) /* text between children: ignored */
            return 0;
        c.p++; /* '<' */
        if (*c.p == '/') {
            c.p--;
            if (!read_end_tag(&c, root))
                return 0;
            break;
        }
        if (!read_name(&c, &name) || !read_attrs(&c, names, values, &n_attrs))
            return 0;
        int empty = *c.p == '/';
        if (empty) {
            if (c.end - c.p < 2 || c.p[1] != '>')
                return 0;
            c.p += 2;
            text.s = c.p;
            text.n = 0;
        }
        else {
            c.p++; /* '>' */
            if (!read_text(&c, &text) || !read_end_tag(&c, name))
                return 0; /* a grandchild, a reference, a mismatched end tag */
            text = strip(text);
        }
        if (span_eq(name, "IPOC", 4)) {
            /* the last <IPOC> counts, as in the general parser */
            if (text.n == 0 || text.n > 20)
                return 0;
            unsigned long long v = 0;
            for (Py_ssize_t i = 0; i < text.n; i++) {
                unsigned char d = text.s[i];
                if (d < '0' || d > '9')
                    return 0;
                if (v > (18446744073709551615ULL - (d - '0')) / 10ULL)
                    return 0; /* >= 2**64 */
                v = v * 10ULL + (d - '0');
            }
            ipoc = v;
            have_ipoc = 1;
        }
        for (Py_ssize_t i = 0; i < n_tags; i++) {
            if (!span_same(want[i].element, name))
                continue;
            want[i].found = 0; /* the last element of that name counts */
            if (want[i].attr.n == 0) {
                want[i].value = text;
                want[i].found = 1;
                continue;
            }
            for (int a = 0; a < n_attrs; a++) {
                if (span_same(names[a], want[i].attr)) {
                    want[i].value = values[a];
                    want[i].found = 1;
                }
            }
        }
    }
    skip_ws(&c);
    if (c.p != c.end || !have_ipoc)
        return 0;
    *ipoc_out = ipoc;
    return 1;
}

int
lfd_scan_ipoc(const unsigned char *data, Py_ssize_t len, unsigned long long *ipoc)
{
    return scan_packet(data, len, NULL, 0, ipoc);
}

PyDoc_STRVAR(scan_rob_doc,
"scan_rob(data, tags=()) -> ipoc, (ipoc, texts) or None\n\n"
"Recognise a canonical RSI controller packet: <Rob ...> whose children are empty elements\n"
"or elements with text, one of them <IPOC> with an unsigned 64-bit integer, in a strict\n"
"ASCII subset of XML. Returns its IPOC (int) or, with tags (SEND tags such as 'AnIn.a1'\n"
"or 'ForceN'), (ipoc, texts): each tag's attribute value or stripped text, the last\n"
"element of that name counting. None when the packet is not in the subset or a tag is\n"
"missing: rsi.parse_rob then decides (the same answer, or the RsiError).");

static PyObject *
scan_rob(PyObject *Py_UNUSED(self), PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs < 1 || nargs > 2) {
        PyErr_SetString(PyExc_TypeError, "scan_rob(data, tags=())");
        return NULL;
    }
    Py_buffer view;
    if (PyObject_GetBuffer(args[0], &view, PyBUF_SIMPLE) < 0)
        return NULL;
    PyObject *result = NULL;
    PyObject *tags = nargs == 2 ? args[1] : NULL;
    Py_ssize_t n_tags = 0;
    wanted want[MAX_TAGS];
    PyObject *tag_bytes[MAX_TAGS] = {NULL};

    if (tags != NULL) {
        if (!PyTuple_Check(tags)) {
            PyErr_SetString(PyExc_TypeError, "tags must be a tuple of str");
            goto done;
        }
        n_tags = PyTuple_GET_SIZE(tags);
        if (n_tags > MAX_TAGS) {
            PyErr_SetString(PyExc_ValueError, "at most 8 tags");
            goto done;
        }
        for (Py_ssize_t i = 0; i < n_tags; i++) {
            PyObject *t = PyTuple_GET_ITEM(tags, i);
            if (!PyUnicode_Check(t)) {
                PyErr_SetString(PyExc_TypeError, "tags must be a tuple of str");
                goto done;
            }
            tag_bytes[i] = PyUnicode_AsASCIIString(t);
            if (tag_bytes[i] == NULL)
                goto done;
            const unsigned char *s = (const unsigned char *)PyBytes_AS_STRING(tag_bytes[i]);
            Py_ssize_t len = PyBytes_GET_SIZE(tag_bytes[i]);
            const unsigned char *dot = memchr(s, '.', (size_t)len);
            want[i].element.s = s;
            want[i].element.n = dot ? dot - s : len;
            want[i].attr.s = dot ? dot + 1 : s + len;
            want[i].attr.n = dot ? len - (dot - s) - 1 : 0;
            want[i].found = 0;
        }
    }

    unsigned long long ipoc = 0;
    if (!scan_packet(view.buf, view.len, want, n_tags, &ipoc))
        goto not_canonical;

    PyObject *number = PyLong_FromUnsignedLongLong(ipoc);
    if (number == NULL || tags == NULL) {
        result = number;
        goto done;
    }
    PyObject *texts = PyTuple_New(n_tags);
    if (texts == NULL) {
        Py_DECREF(number);
        goto done;
    }
    for (Py_ssize_t i = 0; i < n_tags; i++) {
        if (!want[i].found) {
            Py_DECREF(number);
            Py_DECREF(texts);
            goto not_canonical;
        }
        PyObject *s = PyUnicode_DecodeASCII((const char *)want[i].value.s, want[i].value.n,
                                            NULL);
        if (s == NULL) {
            Py_DECREF(number);
            Py_DECREF(texts);
            goto done;
        }
        PyTuple_SET_ITEM(texts, i, s);
    }
    result = PyTuple_Pack(2, number, texts);
    Py_DECREF(number);
    Py_DECREF(texts);
    goto done;

not_canonical:
    result = Py_None;
    Py_INCREF(result);
done:
    for (Py_ssize_t i = 0; i < MAX_TAGS; i++)
        Py_XDECREF(tag_bytes[i]);
    PyBuffer_Release(&view);
    return result;
}

/* --------------------------------------------- render(parts, values, order, counter) */

PyDoc_STRVAR(render_doc,
"render(parts, values, order, counter) -> bytes\n\n"
"parts[0] + f'{values[order[0]]:.6f}' + parts[1] + ... + parts[n] + str(counter) +\n"
"parts[n + 1], n = len(order): the answer of a compiled RSI template (rsi.SenEncoder's\n"
"parts and order). A non-finite value is written 0.000000; counter is an int in\n"
"0 .. 2**64 - 1.");


/* Exactly what snprintf(w, NUMBER_ROOM, "%.6f", v) writes, without printf's exact
 * multi-precision conversion where it is not needed: for |v| < 1000 (every correction),
 * x = |v| * 1e6 is within 1.2e-7 of the exact product, so unless x is within 1e-6 of a
 * half-integer, the nearest integer to x is the correctly rounded number of millionths.
 * Near a tie, and for larger values, printf decides. Returns the length written. */
static int
format_fixed6(char *w, double v)
{
    double a = fabs(v);
    if (!(a < 1000.0))
        return snprintf(w, NUMBER_ROOM, "%.6f", v);
    double x = a * 1e6;
    double whole = floor(x);
    double frac = x - whole;
    if (fabs(frac - 0.5) < 1e-6)
        return snprintf(w, NUMBER_ROOM, "%.6f", v);
    unsigned long long n = (unsigned long long)whole + (frac > 0.5 ? 1ULL : 0ULL);
    unsigned long long units = n / 1000000ULL, millionths = n % 1000000ULL;
    char *p = w;
    if (signbit(v)) /* as printf: "-0.000000" for -0.0 and for -1e-9 */
        *p++ = '-';
    char digits[8];
    int k = 0;
    do {
        digits[k++] = (char)('0' + units % 10ULL);
        units /= 10ULL;
    } while (units > 0);
    while (k > 0)
        *p++ = digits[--k];
    *p++ = '.';
    for (int i = 5; i >= 0; i--) {
        p[i] = (char)('0' + millionths % 10ULL);
        millionths /= 10ULL;
    }
    p += 6;
    return (int)(p - w);
}

/* The answer into w: parts (a checked tuple of n + 2 bytes) around the n numbers and the
 * counter. w has room for 24 + n * NUMBER_ROOM + the parts' bytes. Returns the end. */
char *
lfd_render_into(char *w, PyObject *parts, const double *numbers, Py_ssize_t n,
                unsigned long long counter)
{
    for (Py_ssize_t i = 0; i < n + 2; i++) {
        PyObject *p = PyTuple_GET_ITEM(parts, i);
        memcpy(w, PyBytes_AS_STRING(p), (size_t)PyBytes_GET_SIZE(p));
        w += PyBytes_GET_SIZE(p);
        if (i < n)
            w += format_fixed6(w, numbers[i]);
        else if (i == n)
            w += snprintf(w, 24, "%llu", counter);
    }
    return w;
}

static PyObject *
render(PyObject *Py_UNUSED(self), PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 4 || !PyTuple_Check(args[0]) || !PyTuple_Check(args[1]) ||
        !PyTuple_Check(args[2])) {
        PyErr_SetString(PyExc_TypeError,
                        "render(parts: tuple, values: tuple, order: tuple, counter)");
        return NULL;
    }
    PyObject *parts = args[0], *values = args[1], *order = args[2];
    Py_ssize_t n = PyTuple_GET_SIZE(order), n_values = PyTuple_GET_SIZE(values);
    if (n > MAX_SLOTS || PyTuple_GET_SIZE(parts) != n + 2) {
        PyErr_SetString(PyExc_ValueError, "parts must be len(order) + 2 (at most 16 slots)");
        return NULL;
    }
    unsigned long long counter = PyLong_AsUnsignedLongLong(args[3]);
    if (counter == (unsigned long long)-1 && PyErr_Occurred())
        return NULL;
    double numbers[MAX_SLOTS];
    Py_ssize_t total = 24; /* the counter's digits */
    for (Py_ssize_t i = 0; i < n; i++) {
        Py_ssize_t k = PyLong_AsSsize_t(PyTuple_GET_ITEM(order, i));
        if (k == -1 && PyErr_Occurred())
            return NULL;
        if (k < 0 || k >= n_values) {
            PyErr_SetString(PyExc_IndexError, "order names a value that is not there");
            return NULL;
        }
        double v = PyFloat_AsDouble(PyTuple_GET_ITEM(values, k));
        if (v == -1.0 && PyErr_Occurred())
            return NULL;
        numbers[i] = isfinite(v) ? v : 0.0; /* never NaN/inf on the wire */
        total += NUMBER_ROOM;
    }
    for (Py_ssize_t i = 0; i < n + 2; i++) {
        PyObject *p = PyTuple_GET_ITEM(parts, i);
        if (!PyBytes_Check(p)) {
            PyErr_SetString(PyExc_TypeError, "parts must be bytes");
            return NULL;
        }
        total += PyBytes_GET_SIZE(p);
    }
    PyObject *out = PyBytes_FromStringAndSize(NULL, total);
    if (out == NULL)
        return NULL;
    char *start = PyBytes_AS_STRING(out);
    char *w = lfd_render_into(start, parts, numbers, n, counter);
    if (_PyBytes_Resize(&out, w - start) < 0)
        return NULL;
    return out;
}

/* ------------------------------------------------------------------- memory locking */

PyDoc_STRVAR(lock_memory_doc,
"lock_memory(future=True) -> None\n\n"
"mlockall(MCL_CURRENT | MCL_FUTURE): every page of this process stays resident and new\n"
"mappings are faulted in when made, so the per-packet path never waits for a page (a\n"
"real-time process's usual set-up). OSError when not permitted (RLIMIT_MEMLOCK).");

static PyObject *
lock_memory(PyObject *Py_UNUSED(self), PyObject *const *args, Py_ssize_t nargs)
{
    int future = 1;
    if (nargs > 1) {
        PyErr_SetString(PyExc_TypeError, "lock_memory(future=True)");
        return NULL;
    }
    if (nargs == 1 && (future = PyObject_IsTrue(args[0])) < 0)
        return NULL;
    if (mlockall(MCL_CURRENT | (future ? MCL_FUTURE : 0)) != 0)
        return PyErr_SetFromErrno(PyExc_OSError);
    Py_RETURN_NONE;
}

PyDoc_STRVAR(unlock_memory_doc, "unlock_memory() -> None\n\nmunlockall(): undo lock_memory.");

static PyObject *
unlock_memory(PyObject *Py_UNUSED(self), PyObject *Py_UNUSED(ignored))
{
    if (munlockall() != 0)
        return PyErr_SetFromErrno(PyExc_OSError);
    Py_RETURN_NONE;
}

/* ------------------------------------------------------------------------------ module */

static PyMethodDef methods[] = {
    {"drain_newest", (PyCFunction)(void (*)(void))drain_newest, METH_FASTCALL,
     drain_newest_doc},
    {"recv_cycle", (PyCFunction)(void (*)(void))recv_cycle, METH_FASTCALL, recv_cycle_doc},
    {"scan_rob", (PyCFunction)(void (*)(void))scan_rob, METH_FASTCALL, scan_rob_doc},
    {"lock_memory", (PyCFunction)(void (*)(void))lock_memory, METH_FASTCALL, lock_memory_doc},
    {"unlock_memory", unlock_memory, METH_NOARGS, unlock_memory_doc},
    {"render", (PyCFunction)(void (*)(void))render, METH_FASTCALL, render_doc},
    {"scan_egm", lfd_scan_egm_py, METH_O,
     "scan_egm(data) -> (seqno, tm) or None: a canonical EgmRobot of type DATA recognised\n"
     "(_egm.c); None: egm.parse_robot decides."},
    {"render_egm", (PyCFunction)(void (*)(void))lfd_render_egm_py, METH_FASTCALL,
     "render_egm(seqno, tm, x, y, z, ex, ey, ez) -> bytes: egm.encode_sensor's message."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_wire",
    "The cell bridge's per-packet wire work, compiled (see lfd_deburr.cell.wire).", -1,
    methods, NULL, NULL, NULL, NULL,
};

PyMODINIT_FUNC
PyInit__wire(void)
{
    PyObject *m = PyModule_Create(&module);
    if (m != NULL && lfd_add_cycle_type(m) < 0) {
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
