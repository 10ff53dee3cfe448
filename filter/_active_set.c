/* Compiled twin of filter.qp.certified_guess_numpy: a few active-set changes on the QP of Eq. (2).
 *
 *     minimise |u - u_des|^2  s.t.  a_i u >= b_i (i < m),  |u_j| <= u_max
 *
 * The numpy implementation in qp.py is the reference: this file follows it step by step (same
 * working-set rule, same Gram solve by the adjugate with the same singularity test, same row
 * tolerance, same tie-breaking: the first most violated constraint) and the tests compare the two,
 * and both with brute-force active-set enumeration. It exists only because the QP of a control
 * step has a handful of rows and numpy's per-call overhead dominates there.
 *
 * certified_guess(u_des[3], a[m*3], b[m], u_max, row_tolerance, start[k] int64, out_u[3]) -> bool
 * Constraint j < m is row j; m + i (i < 3) is the upper face -u_i >= -u_max; m + 3 + i the lower
 * face u_i >= -u_max. True (out_u written) only for a point that satisfies the KKT conditions.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>

typedef struct {
    const double *a, *b;
    Py_ssize_t m;
    double u_max, tol;
} Problem;

static void constraint(const Problem *pr, Py_ssize_t j, double g[3], double *d) {
    if (j < pr->m) {
        for (int c = 0; c < 3; c++) g[c] = pr->a[3 * j + c];
        *d = pr->b[j];
        return;
    }
    Py_ssize_t face = j - pr->m;
    for (int c = 0; c < 3; c++) g[c] = 0.0;
    g[face % 3] = face < 3 ? -1.0 : 1.0;
    *d = -pr->u_max;
}

/* Slack of constraint j at u in units of the row tolerance (qp.row_slack). */
static double slack(const Problem *pr, Py_ssize_t j, const double u[3], double speed) {
    double g[3], d;
    constraint(pr, j, g, &d);
    double norm = sqrt(g[0] * g[0] + g[1] * g[1] + g[2] * g[2]);
    return (g[0] * u[0] + g[1] * u[1] + g[2] * u[2] - d) / (pr->tol * (1.0 + fabs(d) + norm * speed));
}

/* Solve the n x n Gram system m x = r (n <= 3) as qp._solve_spd does; 0 if (nearly) singular. */
static int solve_gram(int n, double m[3][3], const double r[3], double x[3]) {
    if (n == 1) {
        if (!(m[0][0] > 1e-300)) return 0;
        x[0] = r[0] / m[0][0];
        return 1;
    }
    if (n == 2) {
        double a = m[0][0], b = m[0][1], d = m[1][1];
        double det = a * d - b * b;
        if (!(det > 1e-12 * a * d)) return 0;
        x[0] = (d * r[0] - b * r[1]) / det;
        x[1] = (a * r[1] - b * r[0]) / det;
        return 1;
    }
    double a = m[0][0], b = m[0][1], c = m[0][2], d = m[1][1], e = m[1][2], f = m[2][2];
    double adj[3][3] = {{d * f - e * e, c * e - b * f, b * e - c * d},
                        {c * e - b * f, a * f - c * c, b * c - a * e},
                        {b * e - c * d, b * c - a * e, a * d - b * b}};
    double det = a * adj[0][0] + b * adj[0][1] + c * adj[0][2];
    if (!(det > 1e-12 * a * d * f)) return 0;
    for (int i = 0; i < 3; i++) x[i] = (adj[i][0] * r[0] + adj[i][1] * r[1] + adj[i][2] * r[2]) / det;
    return 1;
}

/* qp._active_set_search: 1 and u written on success. */
static int search(const Problem *pr, const double u_des[3], Py_ssize_t *work, int n_work, int max_changes,
                  double u[3]) {
    Py_ssize_t total = pr->m + 6;
    for (int it = 0; it <= max_changes; it++) {
        for (int c = 0; c < 3; c++) u[c] = u_des[c];
        if (n_work) {
            double g[3][3], d[3], gram[3][3], r[3], lam[3];
            for (int i = 0; i < n_work; i++) constraint(pr, work[i], g[i], &d[i]);
            for (int i = 0; i < n_work; i++) {
                for (int k = 0; k < n_work; k++)
                    gram[i][k] = g[i][0] * g[k][0] + g[i][1] * g[k][1] + g[i][2] * g[k][2];
                r[i] = d[i] - (g[i][0] * u_des[0] + g[i][1] * u_des[1] + g[i][2] * u_des[2]);
            }
            if (!solve_gram(n_work, gram, r, lam)) return 0;
            int low = 0;
            for (int i = 1; i < n_work; i++)
                if (lam[i] < lam[low]) low = i;
            if (lam[low] < -1e-9) {
                for (int i = low; i + 1 < n_work; i++) work[i] = work[i + 1];
                n_work--;
                continue;
            }
            for (int i = 0; i < n_work; i++)
                for (int c = 0; c < 3; c++) u[c] += g[i][c] * lam[i];
        }
        double speed = sqrt(u[0] * u[0] + u[1] * u[1] + u[2] * u[2]);
        Py_ssize_t worst = 0;
        double worst_slack = INFINITY;
        for (Py_ssize_t j = 0; j < total; j++) {
            double s = slack(pr, j, u, speed);
            if (s < worst_slack || isnan(s)) {
                worst_slack = s;
                worst = j;
                if (isnan(s)) break;
            }
        }
        if (worst_slack >= -1.0) return 1;
        if (isnan(worst_slack) || n_work == 3) return 0;
        for (int i = 0; i < n_work; i++)
            if (work[i] == worst) return 0;
        work[n_work++] = worst;
    }
    return 0;
}

static int need(Py_buffer *b, Py_ssize_t n, Py_ssize_t item, const char *name) {
    if (b->len != n * item) {
        PyErr_Format(PyExc_ValueError, "%s: expected %zd values of %zd bytes, got %zd bytes", name, n, item, b->len);
        return 0;
    }
    return 1;
}

static PyObject *certified_guess(PyObject *self, PyObject *args) {
    Py_buffer ud, ab, bb, sb, ob;
    double u_max, tol;
    if (!PyArg_ParseTuple(args, "y*y*y*ddy*w*", &ud, &ab, &bb, &u_max, &tol, &sb, &ob)) return NULL;
    Py_buffer *all[] = {&ud, &ab, &bb, &sb, &ob};
    Py_ssize_t m = bb.len / (Py_ssize_t)sizeof(double);
    Py_ssize_t k = sb.len / (Py_ssize_t)sizeof(long long);
    int ok = need(&ud, 3, sizeof(double), "u_des") && need(&ab, 3 * m, sizeof(double), "a") &&
             need(&bb, m, sizeof(double), "b") && need(&sb, k, sizeof(long long), "start") &&
             need(&ob, 3, sizeof(double), "out_u");
    const long long *start = sb.buf;
    for (Py_ssize_t i = 0; ok && i < k; i++) {
        if (start[i] < 0 || start[i] >= m + 6) {
            PyErr_Format(PyExc_IndexError, "start[%zd] = %lld is out of range for %zd constraints", i, start[i], m + 6);
            ok = 0;
        }
    }
    int found = 0;
    if (ok) {
        Problem pr = {ab.buf, bb.buf, m, u_max, tol};
        const double *u_des = ud.buf;
        double u[3];
        Py_ssize_t work[4];
        int n_start = k < 3 ? (int)k : 3;
        for (int i = 0; i < n_start; i++) work[i] = (Py_ssize_t)start[i];
        found = n_start && search(&pr, u_des, work, n_start, 3, u);
        if (!found) found = search(&pr, u_des, work, 0, 4, u);
        if (found) {
            for (int c = 0; c < 3; c++) u[c] = u[c] > u_max ? u_max : (u[c] < -u_max ? -u_max : u[c]);
            double speed = sqrt(u[0] * u[0] + u[1] * u[1] + u[2] * u[2]);
            found = isfinite(u[0]) && isfinite(u[1]) && isfinite(u[2]);
            for (Py_ssize_t j = 0; found && j < m; j++)
                if (!(slack(&pr, j, u, speed) >= -1.0)) found = 0;
            if (found) {
                double *out = ob.buf;
                for (int c = 0; c < 3; c++) out[c] = u[c];
            }
        }
    }
    for (int i = 0; i < 5; i++) PyBuffer_Release(all[i]);
    if (!ok) return NULL;
    return PyBool_FromLong(found);
}

static PyMethodDef methods[] = {
    {"certified_guess", certified_guess, METH_VARARGS, "Compiled qp.certified_guess; see filter/qp.py."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_active_set", NULL, -1, methods};

PyMODINIT_FUNC PyInit__active_set(void) { return PyModule_Create(&module); }
