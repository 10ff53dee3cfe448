/* Compiled twin of filter.pruning._SizeClass.query_numpy: the ball query of one size class's grid.
 *
 * The numpy implementation in pruning.py is the reference: this file follows it (same cells, same
 * per-column z-runs, same exact bounding-sphere test) and the tests compare the two, and both with
 * brute force. It exists only because a control step makes a few ball queries and numpy's per-call
 * overhead dominates there.
 *
 * query(centre[3], radius, r_max, origin[3], h, dims[3] int64, keys[K] int64 sorted ascending,
 *       centres[K*3], radii[K]) -> bytes of int64 positions p (ascending) with
 *       |centres[p] - centre| <= radius + radii[p], searched among the cells of edge h that meet
 *       B(centre, radius + r_max); cell (ix, iy, iz) has key (ix * dims[1] + iy) * dims[2] + iz.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdlib.h>
#include <string.h>

static int need(Py_buffer *b, Py_ssize_t n, Py_ssize_t item, const char *name) {
    if (b->len != n * item) {
        PyErr_Format(PyExc_ValueError, "%s: expected %zd values of %zd bytes, got %zd bytes", name, n, item, b->len);
        return 0;
    }
    return 1;
}

static long long floor_clamped(double x, long long lo, long long hi) {
    if (!(x > (double)lo)) return lo; /* also NaN */
    if (x >= (double)hi) return hi;
    return (long long)floor(x);
}

/* First position in keys[0..n) whose key is >= target. */
static Py_ssize_t lower_bound(const long long *keys, Py_ssize_t n, long long target) {
    Py_ssize_t lo = 0, hi = n;
    while (lo < hi) {
        Py_ssize_t mid = lo + (hi - lo) / 2;
        if (keys[mid] < target) lo = mid + 1; else hi = mid;
    }
    return lo;
}

typedef struct {
    long long *data;
    Py_ssize_t count, capacity;
} Hits;

static int push(Hits *hits, long long value) {
    if (hits->count == hits->capacity) {
        Py_ssize_t capacity = hits->capacity ? 2 * hits->capacity : 1024;
        long long *grown = realloc(hits->data, (size_t)capacity * sizeof(long long));
        if (!grown) return 0;
        hits->data = grown;
        hits->capacity = capacity;
    }
    hits->data[hits->count++] = value;
    return 1;
}

static PyObject *query(PyObject *self, PyObject *args) {
    Py_buffer c, o, dm, ky, ce, ra;
    double radius, r_max, h;
    if (!PyArg_ParseTuple(args, "y*ddy*dy*y*y*y*", &c, &radius, &r_max, &o, &h, &dm, &ky, &ce, &ra)) return NULL;
    Py_buffer *all[] = {&c, &o, &dm, &ky, &ce, &ra};
    Py_ssize_t k = ky.len / (Py_ssize_t)sizeof(long long);
    int ok = need(&c, 3, sizeof(double), "centre") && need(&o, 3, sizeof(double), "origin") &&
             need(&dm, 3, sizeof(long long), "dims") && need(&ky, k, sizeof(long long), "keys") &&
             need(&ce, 3 * k, sizeof(double), "centres") && need(&ra, k, sizeof(double), "radii");
    if (ok && !(isfinite(radius) && radius >= 0 && isfinite(r_max) && r_max >= 0 && isfinite(h) && h > 0)) {
        PyErr_SetString(PyExc_ValueError, "radius and r_max must be finite and >= 0, h finite and > 0");
        ok = 0;
    }
    const double *q = c.buf, *org = o.buf, *cen = ce.buf, *rad = ra.buf;
    const long long *dims = dm.buf, *keys = ky.buf;
    if (ok && !(isfinite(q[0]) && isfinite(q[1]) && isfinite(q[2]))) {
        PyErr_SetString(PyExc_ValueError, "centre must be finite");
        ok = 0;
    }
    Hits hits = {NULL, 0, 0};
    int oom = 0;
    if (ok) {
        Py_BEGIN_ALLOW_THREADS
        double reach = radius + r_max;
        long long lo[3], hi[3];
        int empty = 0;
        for (int a = 0; a < 3; a++) {
            lo[a] = floor_clamped((q[a] - reach - org[a]) / h, 0, dims[a] - 1);
            hi[a] = floor_clamped((q[a] + reach - org[a]) / h, 0, dims[a] - 1);
            /* The ball misses the grid's extent along this axis. */
            if (q[a] + reach < org[a] || q[a] - reach > org[a] + (double)dims[a] * h) empty = 1;
        }
        for (long long ix = lo[0]; !empty && !oom && ix <= hi[0]; ix++) {
            double gx = org[0] + (double)ix * h;
            double dx = fmax(fmax(gx - q[0], q[0] - gx - h), 0.0);
            for (long long iy = lo[1]; !oom && iy <= hi[1]; iy++) {
                double gy = org[1] + (double)iy * h;
                double dy = fmax(fmax(gy - q[1], q[1] - gy - h), 0.0);
                double d2 = dx * dx + dy * dy;
                if (d2 > reach * reach) continue;
                double dz = sqrt(reach * reach - d2);
                double z_lo = floor((q[2] - dz - org[2]) / h), z_hi = floor((q[2] + dz - org[2]) / h);
                if (z_hi < 0 || z_lo > (double)(dims[2] - 1)) continue;
                long long base = (ix * dims[1] + iy) * dims[2];
                long long k_lo = base + (z_lo < 0 ? 0 : (long long)z_lo);
                long long k_hi = base + (z_hi > (double)(dims[2] - 1) ? dims[2] - 1 : (long long)z_hi);
                for (Py_ssize_t j = lower_bound(keys, k, k_lo); j < k && keys[j] <= k_hi; j++) {
                    const double *m = cen + 3 * j;
                    double ex = m[0] - q[0], ey = m[1] - q[1], ez = m[2] - q[2];
                    double limit = radius + rad[j];
                    if (ex * ex + ey * ey + ez * ez <= limit * limit && !push(&hits, (long long)j)) {
                        oom = 1;
                        break;
                    }
                }
            }
        }
        Py_END_ALLOW_THREADS
    }
    for (int i = 0; i < 6; i++) PyBuffer_Release(all[i]);
    PyObject *out = NULL;
    if (oom) PyErr_NoMemory();
    else if (ok) out = PyBytes_FromStringAndSize((const char *)hits.data, hits.count * (Py_ssize_t)sizeof(long long));
    free(hits.data);
    return out;
}

static PyMethodDef methods[] = {
    {"query", query, METH_VARARGS, "Compiled ball query of one size class; see filter/pruning.py."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_grid", NULL, -1, methods};

PyMODINIT_FUNC PyInit__grid(void) { return PyModule_Create(&module); }
