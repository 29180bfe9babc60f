/* The backward Riccati recursion of core.riccati on numeric blocks, all N stages in one call.

   Stage k (N-1 down to 0) takes V_{k+1} = (P, p, G) and the stage's dynamics Jacobian J (nz x nzu,
   nzu = nz + m, sparse: CSC column pointers jcol, row indices jrow, values at Jst + k * nnzJ), the
   upper triangle of its Lagrangian Hessian (CSC hcol, hrow, values at Hst + k * nnzH), gradient g,
   continuity residual f, free-control mask d, barrier diagonal sig and regularisation delta, and
   computes

     Q = H + J' P J + delta I (+ diag(sig) on the controls), q = g + J'(P f + p), Gq = J' G,
     Quu_m = D Quu D + I - D, rhs = D [Quz, qu, Gu], X = Quu_m^-1 rhs by an unpivoted LDL',
     K, k, E = -X, P_k = Qzz + (D Quz)' K (symmetrised), p_k = qz + (D Quz)' k, G_k = Gz + (D Quz)' E

   with the smallest pivot, the number of negative pivots and the smallest |pivot| of the LDL'
   (their signs are the inertia of Quu_m). Cost: about nnz(J) (nz + nzu / 2 + 1 + nT) multiply-adds
   for the products (the upper triangle of J' P J only) plus m^2 (nz + nT) for the rest, with no generated code: the same values as the
   generated riccati_bwd kernel (core.riccati._stage_sx) to rounding. Buffers as core.stagewise's
   _bind_step lays them out: P (N+1) x nz*nz, pv (N+1) x nz, G (N+1) x sG column-major nz x nT,
   Kb N x m*nz column-major m x nz, kv N x m, E N x sE column-major m x nT. work: at least
   sooc_riccati_work(nz, m, nT) doubles. Compiled once per machine (core.riccati_dense). */
#include <math.h>
#include <string.h>

typedef long long cint;

/* out[0..n) += sum over the non-zeros i in [lo, hi) of v[i] * rows[idx[i] * stride + 0..n), four
   at a time (one load and store of out per four rows) */
static void gather_axpy(double *restrict out, cint n, const double *restrict v, const cint *restrict idx,
                        cint lo, cint hi, const double *restrict rows, cint stride) {
    cint i = lo;
    for (; i + 4 <= hi; i += 4) {
        const double v0 = v[i], v1 = v[i + 1], v2 = v[i + 2], v3 = v[i + 3];
        const double *restrict r0 = rows + idx[i] * stride, *restrict r1 = rows + idx[i + 1] * stride;
        const double *restrict r2 = rows + idx[i + 2] * stride, *restrict r3 = rows + idx[i + 3] * stride;
        for (cint j = 0; j < n; ++j) out[j] += (v0 * r0[j] + v1 * r1[j]) + (v2 * r2[j] + v3 * r3[j]);
    }
    for (; i < hi; ++i) {
        const double v0 = v[i], *restrict r0 = rows + idx[i] * stride;
        for (cint j = 0; j < n; ++j) out[j] += v0 * r0[j];
    }
}

long long sooc_riccati_work(cint nz, cint m, cint nT) {
    cint nzu = nz + m, W = nzu + 1 + nT, C = nz + 1 + nT;
    return W * nz * 2 + nzu * W + nzu * nzu + m * m * 2 + m * C * 2 + m + 16;
}

int sooc_riccati_dense(cint N, cint nz, cint m, cint nT, cint sG, cint sE,
                       const cint *jcol, const cint *jrow, cint nnzJ,
                       const cint *hcol, const cint *hrow, cint nnzH,
                       double *P, double *pv, double *G,
                       const double *Jst, const double *Hst, const double *Gst, const double *fst,
                       const double *dfree, const double *sigma, double delta,
                       double *Kb, double *kv, double *E, double *piv, double *nneg, double *mabs,
                       double *work) {
    const cint nzu = nz + m, W = nzu + 1 + nT, C = nz + 1 + nT;
    double *RT = work;                 /* W x nz: row c = (P J)[:, c]', row nzu = (P f + p)', then G' */
    double *R = RT + W * nz;           /* nz x W: [P J, P f + p, G] */
    double *M = R + nz * W;            /* nzu x W: J' R */
    double *Q = M + nzu * W;           /* nzu x nzu */
    double *Quu = Q + nzu * nzu;       /* m x m */
    double *L = Quu + m * m;           /* m x m unit lower */
    double *X = L + m * m;             /* m x C: rhs, then the solution */
    double *Y = X + m * C;             /* m x C */
    double *D = Y + m * C;             /* m */
    for (cint k = N - 1; k >= 0; --k) {
        const double *Pk1 = P + (k + 1) * nz * nz, *pk1 = pv + (k + 1) * nz;
        const double *Gk1 = G + (k + 1) * sG;
        const double *Jv = Jst + k * nnzJ, *Hv = Hst + k * nnzH;
        const double *g = Gst + k * nzu, *f = fst + k * nz, *d = dfree + k * m, *sg = sigma + k * m;
        /* RT rows: (P J)[:, c] = sum over column c's non-zeros v P[row, :] (P symmetric) */
        memset(RT, 0, sizeof(double) * W * nz);
        for (cint c = 0; c < nzu; ++c) gather_axpy(RT + c * nz, nz, Jv, jrow, jcol[c], jcol[c + 1], Pk1, nz);
        {
            double *out = RT + nzu * nz;
            for (cint j = 0; j < nz; ++j) out[j] = pk1[j];
            for (cint r = 0; r < nz; ++r) {
                const double v = f[r], *row = Pk1 + r * nz;
                for (cint j = 0; j < nz; ++j) out[j] += v * row[j];
            }
            for (cint t = 0; t < nT; ++t) memcpy(RT + (nzu + 1 + t) * nz, Gk1 + t * nz, sizeof(double) * nz);
        }
        for (cint c = 0; c < W; ++c)
            for (cint r = 0; r < nz; ++r) R[r * W + c] = RT[c * nz + r];
        /* M = J' R: row c = sum over column c's non-zeros v R[row, :], from column c on: J' P J is
           symmetric, so its part left of the diagonal is the mirror of the part computed */
        memset(M, 0, sizeof(double) * nzu * W);
        for (cint c = 0; c < nzu; ++c) gather_axpy(M + c * W + c, W - c, Jv, jrow, jcol[c], jcol[c + 1], R + c, W);
        /* Q = J' P J (mirrored) + H (full from its upper triangle) + delta I (+ sig on the controls) */
        for (cint a = 0; a < nzu; ++a) {
            for (cint b = 0; b < a; ++b) Q[a * nzu + b] = M[b * W + a];
            memcpy(Q + a * nzu + a, M + a * W + a, sizeof(double) * (nzu - a));
        }
        for (cint c = 0; c < nzu; ++c)
            for (cint i = hcol[c]; i < hcol[c + 1]; ++i) {
                const cint r = hrow[i];
                Q[r * nzu + c] += Hv[i];
                if (r != c) Q[c * nzu + r] += Hv[i];
            }
        for (cint a = 0; a < nzu; ++a) Q[a * nzu + a] += delta;
        for (cint i = 0; i < m; ++i) Q[(nz + i) * nzu + nz + i] += sg[i];
        /* the reduced control block and right-hand side [D Quz | d qu | D Gu] */
        for (cint i = 0; i < m; ++i) {
            for (cint j = 0; j < m; ++j)
                Quu[i * m + j] = d[i] * d[j] * Q[(nz + i) * nzu + nz + j] + (i == j ? 1.0 - d[i] : 0.0);
            const double *Mi = M + (nz + i) * W;
            double *xi = X + i * C;
            for (cint b = 0; b < nz; ++b) xi[b] = d[i] * Q[(nz + i) * nzu + b];
            xi[nz] = d[i] * (Mi[nzu] + g[nz + i]);
            for (cint t = 0; t < nT; ++t) xi[nz + 1 + t] = d[i] * Mi[nzu + 1 + t];
        }
        /* unpivoted LDL' of Quu, then X = Quu^-1 rhs */
        double pmin = INFINITY, amin = INFINITY, neg = 0.0;
        for (cint j = 0; j < m; ++j) {
            double dj = Quu[j * m + j];
            for (cint q = 0; q < j; ++q) dj -= L[j * m + q] * L[j * m + q] * D[q];
            D[j] = dj;
            L[j * m + j] = 1.0;
            for (cint i = j + 1; i < m; ++i) {
                double s = Quu[i * m + j];
                for (cint q = 0; q < j; ++q) s -= L[i * m + q] * L[j * m + q] * D[q];
                L[i * m + j] = s / dj;
            }
            if (dj < pmin) pmin = dj;
            if (fabs(dj) < amin) amin = fabs(dj);
            if (dj < 0) neg += 1.0;
        }
        for (cint i = 0; i < m; ++i) {          /* L Y = rhs */
            double *yi = Y + i * C;
            memcpy(yi, X + i * C, sizeof(double) * C);
            for (cint q = 0; q < i; ++q) {
                const double l = L[i * m + q], *yq = Y + q * C;
                for (cint b = 0; b < C; ++b) yi[b] -= l * yq[b];
            }
        }
        for (cint i = m - 1; i >= 0; --i) {     /* D L' X = Y */
            double *xi = X + i * C;
            const double *yi = Y + i * C;
            for (cint b = 0; b < C; ++b) xi[b] = yi[b] / D[i];
            for (cint q = i + 1; q < m; ++q) {
                const double l = L[q * m + i], *xq = X + q * C;
                for (cint b = 0; b < C; ++b) xi[b] -= l * xq[b];
            }
        }
        piv[k] = pmin;
        nneg[k] = neg;
        mabs[k] = amin;
        /* K, k, E = -X; P_k = Qzz + (D Quz)' K; p_k, G_k likewise */
        double *Kk = Kb + k * m * nz, *kk = kv + k * m, *Ek = E + k * sE;
        for (cint i = 0; i < m; ++i) {
            const double *xi = X + i * C;
            for (cint b = 0; b < nz; ++b) Kk[i + m * b] = -xi[b];
            kk[i] = -xi[nz];
            for (cint t = 0; t < nT; ++t) Ek[i + m * t] = -xi[nz + 1 + t];
        }
        double *Pk = P + k * nz * nz, *pk = pv + k * nz, *Gk = G + k * sG;
        for (cint a = 0; a < nz; ++a) {
            double *row = Pk + a * nz;
            memcpy(row, Q + a * nzu, sizeof(double) * nz);
            pk[a] = M[a * W + nzu] + g[a];
            for (cint t = 0; t < nT; ++t) Gk[a + nz * t] = M[a * W + nzu + 1 + t];
        }
        for (cint i = 0; i < m; ++i) {
            if (d[i] == 0.0) continue;
            const double *xi = X + i * C;
            for (cint a = 0; a < nz; ++a) {
                const double qa = d[i] * Q[(nz + i) * nzu + a];   /* (D Quz)[i, a] */
                double *row = Pk + a * nz;
                for (cint b = 0; b < nz; ++b) row[b] -= qa * xi[b];
                pk[a] -= qa * xi[nz];
                for (cint t = 0; t < nT; ++t) Gk[a + nz * t] -= qa * xi[nz + 1 + t];
            }
        }
        for (cint a = 0; a < nz; ++a)
            for (cint b = a + 1; b < nz; ++b) {
                const double s = 0.5 * (Pk[a * nz + b] + Pk[b * nz + a]);
                Pk[a * nz + b] = s;
                Pk[b * nz + a] = s;
            }
    }
    return 0;
}
