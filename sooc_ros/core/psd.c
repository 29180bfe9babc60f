/* The nearest positive semidefinite matrices (in the Frobenius norm) of N symmetric d x d matrices,
   in place: A = V diag(w) V' -> V diag(max(w, 0)) V', each matrix's eigen-decomposition by
   Householder tridiagonalisation and the implicit QL method (Numerical Recipes' tred2 and tqli),
   for the small stage weights of core.feedback. A matrix whose eigenvalues are all >= 0 is
   returned symmetrised, unchanged otherwise. work: at least d^2 + 2 d doubles. Returns the number
   of matrices projected (that had a negative eigenvalue), or -1 when a matrix did not converge in
   MAX_ITER QL iterations per eigenvalue. Compiled once
   per machine (core.feedback). */
#include <float.h>
#include <math.h>
#include <string.h>

typedef long long cint;

#define MAX_ITER 60

/* Householder reduction of the symmetric a (d x d, row-major) to tridiagonal form: diag dd,
   off-diagonal e (e[0] = 0); a becomes the orthogonal transformation (Numerical Recipes' tred2) */
static void tred2(cint n, double *restrict a, double *restrict dd, double *restrict e) {
#define A(i, j) a[(i) * n + (j)]
    for (cint i = n - 1; i > 0; --i) {
        cint l = i - 1;
        double h = 0.0, scale = 0.0;
        if (l > 0) {
            for (cint k = 0; k <= l; ++k) scale += fabs(A(i, k));
            if (scale == 0.0) {
                e[i] = A(i, l);
            } else {
                for (cint k = 0; k <= l; ++k) {
                    A(i, k) /= scale;
                    h += A(i, k) * A(i, k);
                }
                double f = A(i, l);
                double g = (f >= 0.0 ? -sqrt(h) : sqrt(h));
                e[i] = scale * g;
                h -= f * g;
                A(i, l) = f - g;
                f = 0.0;
                for (cint j = 0; j <= l; ++j) {
                    A(j, i) = A(i, j) / h;
                    g = 0.0;
                    for (cint k = 0; k <= j; ++k) g += A(j, k) * A(i, k);
                    for (cint k = j + 1; k <= l; ++k) g += A(k, j) * A(i, k);
                    e[j] = g / h;
                    f += e[j] * A(i, j);
                }
                double hh = f / (h + h);
                for (cint j = 0; j <= l; ++j) {
                    f = A(i, j);
                    e[j] = g = e[j] - hh * f;
                    for (cint k = 0; k <= j; ++k) A(j, k) -= (f * e[k] + g * A(i, k));
                }
            }
        } else {
            e[i] = A(i, l);
        }
        dd[i] = h;
    }
    dd[0] = 0.0;
    e[0] = 0.0;
    for (cint i = 0; i < n; ++i) {
        cint l = i - 1;
        if (dd[i] != 0.0) {
            for (cint j = 0; j <= l; ++j) {
                double g = 0.0;
                for (cint k = 0; k <= l; ++k) g += A(i, k) * A(k, j);
                for (cint k = 0; k <= l; ++k) A(k, j) -= g * A(k, i);
            }
        }
        dd[i] = A(i, i);
        A(i, i) = 1.0;
        for (cint j = 0; j <= l; ++j) A(j, i) = A(i, j) = 0.0;
    }
#undef A
}

/* the eigenvalues (dd) and eigenvectors (z's columns, z on entry tred2's transformation) of the
   tridiagonal (dd, e) by the implicit QL method (Numerical Recipes' tqli); -1: no convergence */
static int tqli(cint n, double *restrict dd, double *restrict e, double *restrict z) {
    for (cint i = 1; i < n; ++i) e[i - 1] = e[i];
    e[n - 1] = 0.0;
    for (cint l = 0; l < n; ++l) {
        int iter = 0;
        cint m;
        do {
            for (m = l; m < n - 1; ++m) {
                double s = fabs(dd[m]) + fabs(dd[m + 1]);
                if (fabs(e[m]) <= DBL_EPSILON * s) break;
            }
            if (m != l) {
                if (iter++ == MAX_ITER) return -1;
                double g = (dd[l + 1] - dd[l]) / (2.0 * e[l]);
                double r = sqrt(g * g + 1.0);
                g = dd[m] - dd[l] + e[l] / (g + (g >= 0.0 ? fabs(r) : -fabs(r)));
                double s = 1.0, c = 1.0, p = 0.0;
                cint i;
                for (i = m - 1; i >= l; --i) {
                    double f = s * e[i], b = c * e[i];
                    e[i + 1] = (r = sqrt(f * f + g * g));  /* (hypot is several times slower; the weights are far from overflow) */
                    if (r == 0.0) {
                        dd[i + 1] -= p;
                        e[m] = 0.0;
                        break;
                    }
                    s = f / r;
                    c = g / r;
                    g = dd[i + 1] - p;
                    r = (dd[i] - g) * s + 2.0 * c * b;
                    dd[i + 1] = g + (p = s * r);
                    g = c * r - b;
                    for (cint k = 0; k < n; ++k) {
                        f = z[k * n + i + 1];
                        z[k * n + i + 1] = s * z[k * n + i] + c * f;
                        z[k * n + i] = c * z[k * n + i] - s * f;
                    }
                }
                if (r == 0.0 && i >= l) continue;
                dd[l] -= p;
                e[l] = g;
                e[m] = 0.0;
            }
        } while (m != l);
    }
    return 0;
}

cint sooc_psd_project(cint N, cint d, double *restrict J, double *restrict work) {
    double *v = work, *w = work + d * d, *e = work + d * d + d;
    cint projected = 0;
    for (cint k = 0; k < N; ++k) {
        double *M = J + k * d * d;
        for (cint i = 0; i < d; ++i)
            for (cint j = 0; j < d; ++j) v[i * d + j] = 0.5 * (M[i * d + j] + M[j * d + i]);
        tred2(d, v, w, e);
        if (tqli(d, w, e, v) != 0) return -1;
        int negative = 0;
        for (cint i = 0; i < d; ++i) negative |= w[i] < 0.0;
        if (!negative) {
            for (cint i = 0; i < d; ++i)
                for (cint j = i + 1; j < d; ++j) M[i * d + j] = M[j * d + i] = 0.5 * (M[i * d + j] + M[j * d + i]);
            continue;
        }
        ++projected;
        for (cint i = 0; i < d; ++i)
            for (cint j = i; j < d; ++j) {
                double s = 0.0;
                for (cint l = 0; l < d; ++l) {
                    if (w[l] > 0.0) s += v[i * d + l] * w[l] * v[j * d + l];
                }
                M[i * d + j] = M[j * d + i] = s;
            }
    }
    return projected;
}
