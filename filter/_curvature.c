/* Compiled twin of filter.distance.point_ellipsoid_curvature (paper Eq. 3-9, contracted).
 *
 * The numpy implementation in distance.py is the reference: this file follows it line by line (same
 * brackets, same Newton iteration, same degenerate case, same stable Hessian entries) and the tests
 * compare the two on every shape and position the reference is checked on. It exists only because
 * a control step evaluates a few hundred ellipsoids and numpy's per-call overhead dominates there.
 *
 * curvature(point[3], velocity[3], means[K*3], rot[K*9] (row-major, columns = axes sorted
 *           descending), axes[K*3], out_sq[K], out_phi[K], out_grad[K*3], out_vhv[K])
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>

#define MAX_NEWTON_ITERS 100

static double finite_or_clamped(double x) {
    if (isnan(x)) return 0.0;
    if (isinf(x)) return x > 0 ? 1e12 : -1e12;
    return x;
}

static void one_ellipsoid(const double *p, const double *v, const double *mu, const double *rot,
                          const double *s, double *out_sq, double *out_phi, double *grad, double *out_vhv) {
    double local[3], sign[3], ph[3], s2[3], num[3], off[3], t[3], y[3], d[3];
    for (int i = 0; i < 3; i++) {
        local[i] = 0.0;
        for (int j = 0; j < 3; j++) local[i] += rot[j * 3 + i] * (p[j] - mu[j]);
        sign[i] = local[i] < 0.0 ? -1.0 : 1.0;
        ph[i] = fabs(local[i]);
        s2[i] = s[i] * s[i];
        num[i] = s[i] * ph[i];
    }
    double s3sq = s2[2];
    double q0 = 0.0, q_mid = 0.0;
    for (int i = 0; i < 3; i++) {
        double r = ph[i] / s[i];
        q0 += r * r;
        double rm = num[i] / (s2[i] - 0.5 * s3sq);
        q_mid += rm * rm;
    }
    int inside = q0 <= 1.0;
    int use_t = inside && q_mid <= 1.0;
    for (int i = 0; i < 3; i++) off[i] = use_t ? (s[i] - s[2]) * (s[i] + s[2]) : s2[i];
    if (use_t) off[2] = 0.0;
    double shift = use_t ? s3sq : 0.0;

    double single_root = -INFINITY, norm_sp = 0.0;
    for (int i = 0; i < 3; i++) {
        double r = num[i] - off[i];
        if (r > single_root) single_root = r;
        norm_sp += num[i] * num[i];
    }
    norm_sp = sqrt(norm_sp);
    double lo, hi;
    if (!inside) {
        lo = fmax(0.0, single_root);
        hi = fmax(lo, norm_sp - s3sq);
    } else if (use_t) {
        lo = fmax(0.0, single_root);
        hi = 0.5 * s3sq;
    } else {
        lo = fmax(-0.5 * s3sq, single_root);
        hi = 0.0;
    }
    int degenerate = 0;
    if (use_t && lo == 0.0) {
        double q = 0.0;
        for (int i = 0; i < 3; i++) {
            double r = num[i] == 0.0 ? 0.0 : num[i] / off[i];
            q += r * r;
        }
        degenerate = q <= 1.0;
    }
    if (degenerate) hi = 0.0;

    double x = lo;
    for (int it = 0; it < MAX_NEWTON_ITERS; it++) {
        double f = -1.0, fp = 0.0;
        for (int i = 0; i < 3; i++) {
            double ti = fmax(x + off[i], 1e-300);
            double r = num[i] / ti;
            double r2 = r * r;
            f += r2;
            fp += r2 / ti;
        }
        double x_new = fmin(fmax(x + 0.5 * f / fp, x), hi);
        if (x_new == x) break;
        x = x_new;
    }
    double lam = x - shift;
    for (int i = 0; i < 3; i++) {
        t[i] = x + off[i];
        y[i] = num[i] == 0.0 ? 0.0 : s2[i] * ph[i] / (t[i] == 0.0 ? 1.0 : t[i]);
    }
    if (degenerate) {
        double rest = 1.0;
        for (int i = 0; i < 3; i++) {
            y[i] = off[i] > 0.0 ? s2[i] * ph[i] / off[i] : 0.0;
            t[i] = off[i];
        }
        for (int i = 0; i < 3; i++) rest -= (y[i] / s[i]) * (y[i] / s[i]);
        y[2] = s[2] * sqrt(fmax(rest, 0.0));
        lam = -s3sq;
    }
    double phi = q0 > 1.0 ? 1.0 : -1.0;
    double sq = 0.0;
    for (int i = 0; i < 3; i++) {
        d[i] = t[i] > 0.0 ? ph[i] * lam / t[i] : ph[i] - y[i];
        sq += d[i] * d[i];
    }

    /* Eq. (9) in the stable form of distance._hessian_hat. */
    double c[3], e[3], diag[3], tjd[3], offd[3];
    for (int i = 0; i < 3; i++) c[i] = y[i] == 0.0 ? 0.0 : y[i] * y[i] / (s2[i] * t[i]);
    e[0] = c[1] + c[2];
    e[1] = c[0] + c[2];
    e[2] = c[0] + c[1];
    for (int i = 0; i < 3; i++) {
        double ratio = y[i] == 0.0 ? 0.0 : y[i] * y[i] / (s2[i] * e[i]);
        diag[i] = finite_or_clamped(1.0 - s2[i] / (t[i] + ratio));
        tjd[i] = y[i] * y[i] / s2[i] + t[i] * e[i];
    }
    static const int pairs[3][2] = {{0, 1}, {0, 2}, {1, 2}};
    for (int k = 0; k < 3; k++) {
        int i = pairs[k][0], j = pairs[k][1];
        double nm = y[i] * y[j];
        offd[k] = finite_or_clamped(nm == 0.0 ? 0.0 : nm / (t[i] * tjd[j]));
    }

    double vh[3];
    for (int b = 0; b < 3; b++) {
        vh[b] = 0.0;
        for (int a = 0; a < 3; a++) vh[b] += v[a] * rot[a * 3 + b] * sign[b];
    }
    double quad = diag[0] * vh[0] * vh[0] + diag[1] * vh[1] * vh[1] + diag[2] * vh[2] * vh[2]
                  + 2.0 * (offd[0] * vh[0] * vh[1] + offd[1] * vh[0] * vh[2] + offd[2] * vh[1] * vh[2]);
    for (int a = 0; a < 3; a++) {
        double g = 0.0;
        for (int b = 0; b < 3; b++) g += rot[a * 3 + b] * sign[b] * d[b];
        grad[a] = 2.0 * phi * g;
    }
    *out_sq = sq;
    *out_phi = phi;
    *out_vhv = 2.0 * phi * quad;
}

static int need(Py_buffer *b, Py_ssize_t n_doubles, const char *name) {
    if (b->len != n_doubles * (Py_ssize_t)sizeof(double)) {
        PyErr_Format(PyExc_ValueError, "%s: expected %zd float64 values, got %zd bytes", name, n_doubles, b->len);
        return 0;
    }
    return 1;
}

static PyObject *curvature(PyObject *self, PyObject *args) {
    Py_buffer p, v, mu, rot, ax, sq, phi, grad, vhv;
    if (!PyArg_ParseTuple(args, "y*y*y*y*y*w*w*w*w*", &p, &v, &mu, &rot, &ax, &sq, &phi, &grad, &vhv)) return NULL;
    Py_buffer *all[] = {&p, &v, &mu, &rot, &ax, &sq, &phi, &grad, &vhv};
    Py_ssize_t k = mu.len / (3 * (Py_ssize_t)sizeof(double));
    int ok = need(&p, 3, "point") && need(&v, 3, "velocity") && need(&mu, 3 * k, "means") &&
             need(&rot, 9 * k, "rotations") && need(&ax, 3 * k, "semi_axes") && need(&sq, k, "out_sq") &&
             need(&phi, k, "out_phi") && need(&grad, 3 * k, "out_grad") && need(&vhv, k, "out_vhv");
    if (ok) {
        const double *pp = p.buf, *vv = v.buf, *m = mu.buf, *r = rot.buf, *a = ax.buf;
        double *o_sq = sq.buf, *o_phi = phi.buf, *o_grad = grad.buf, *o_vhv = vhv.buf;
        Py_BEGIN_ALLOW_THREADS
        for (Py_ssize_t i = 0; i < k; i++)
            one_ellipsoid(pp, vv, m + 3 * i, r + 9 * i, a + 3 * i, o_sq + i, o_phi + i, o_grad + 3 * i, o_vhv + i);
        Py_END_ALLOW_THREADS
    }
    for (int i = 0; i < 9; i++) PyBuffer_Release(all[i]);
    if (!ok) return NULL;
    Py_RETURN_NONE;
}

/* curvature_at(point, velocity, means[N*3], rot[N*9], axes[N*3], idx[K] int64, out_sq[K], out_phi[K],
 * out_grad[K*3], out_vhv[K]): the same for the ellipsoids idx of the whole map, read in place (no gathered
 * copies). Every index is checked against N before any is used. */
static PyObject *curvature_at(PyObject *self, PyObject *args) {
    Py_buffer p, v, mu, rot, ax, ix, sq, phi, grad, vhv;
    if (!PyArg_ParseTuple(args, "y*y*y*y*y*y*w*w*w*w*", &p, &v, &mu, &rot, &ax, &ix, &sq, &phi, &grad, &vhv))
        return NULL;
    Py_buffer *all[] = {&p, &v, &mu, &rot, &ax, &ix, &sq, &phi, &grad, &vhv};
    Py_ssize_t n = mu.len / (3 * (Py_ssize_t)sizeof(double));
    Py_ssize_t k = ix.len / (Py_ssize_t)sizeof(long long);
    int ok = need(&p, 3, "point") && need(&v, 3, "velocity") && need(&mu, 3 * n, "means") &&
             need(&rot, 9 * n, "rotations") && need(&ax, 3 * n, "semi_axes") && need(&sq, k, "out_sq") &&
             need(&phi, k, "out_phi") && need(&grad, 3 * k, "out_grad") && need(&vhv, k, "out_vhv");
    if (ok && ix.len != k * (Py_ssize_t)sizeof(long long)) {
        PyErr_SetString(PyExc_ValueError, "idx: expected int64 values");
        ok = 0;
    }
    const long long *idx = ix.buf;
    for (Py_ssize_t j = 0; ok && j < k; j++) {
        if (idx[j] < 0 || idx[j] >= n) {
            PyErr_Format(PyExc_IndexError, "idx[%zd] = %lld is out of range for %zd ellipsoids", j, idx[j], n);
            ok = 0;
        }
    }
    if (ok) {
        const double *pp = p.buf, *vv = v.buf, *m = mu.buf, *r = rot.buf, *a = ax.buf;
        double *o_sq = sq.buf, *o_phi = phi.buf, *o_grad = grad.buf, *o_vhv = vhv.buf;
        Py_BEGIN_ALLOW_THREADS
        for (Py_ssize_t j = 0; j < k; j++) {
            Py_ssize_t i = (Py_ssize_t)idx[j];
            one_ellipsoid(pp, vv, m + 3 * i, r + 9 * i, a + 3 * i, o_sq + j, o_phi + j, o_grad + 3 * j, o_vhv + j);
        }
        Py_END_ALLOW_THREADS
    }
    for (int i = 0; i < 10; i++) PyBuffer_Release(all[i]);
    if (!ok) return NULL;
    Py_RETURN_NONE;
}

static PyMethodDef methods[] = {
    {"curvature", curvature, METH_VARARGS, "Compiled point_ellipsoid_curvature; see filter/distance.py."},
    {"curvature_at", curvature_at, METH_VARARGS, "curvature of the ellipsoids idx of a map, read in place."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_curvature", NULL, -1, methods};

PyMODINIT_FUNC PyInit__curvature(void) { return PyModule_Create(&module); }
