/* The condensed backend's loops (condensed.py, pdas.py's KroneckerSystem), compiled for the
 * host by native.py: the condensing, the rows at the warm start, K v and CG.
 *
 * numpy runs them as dozens of batched calls a tick, and at a few vehicles the calls, not the
 * arithmetic, are the cost; here each is one pass, in numpy's layouts, over the nonzero half
 * of the block lower triangular sensitivities. Every loop over columns is contiguous, for the
 * compiler to vectorise.
 */
#include <math.h>
#include <stddef.h>

typedef double v4 __attribute__((vector_size(32)));
typedef double v4u __attribute__((vector_size(32), aligned(8), may_alias)); /* unaligned access */

/* sum_m a[m lda] x[m]: a row of a column-major block times x */
static inline double dot8(const double *a, int lda, const double *x)
{
    double s = 0.0;
    for (int m = 0; m < 8; ++m)
        s += a[m * lda] * x[m];
    return s;
}

/* out (8 rows of stride C) = A in, po (3 rows) = Pa in, on columns [0, c): four columns at a
 * time, each row of in loaded once for all eleven products (a product per row pair loads and
 * stores the output at every step: 2.2x slower). tri: A's upper-right quarter is zero. */
static void product(const double *restrict A, const double *restrict Pa, const double *restrict in,
                    int C, int c, double *restrict out, double *restrict po, int tri)
{
    int j = 0;
    for (; j + 4 <= c; j += 4) {
        v4 x[8];
        for (int m = 0; m < 8; ++m)
            x[m] = *(const v4u *)(in + (size_t)m * C + j);
        for (int r = 0; r < 8; ++r) {
            v4 acc = A[r] * x[0];
            const int me = (tri && r < 4) ? 4 : 8;
            for (int m = 1; m < me; ++m)
                acc += A[m * 8 + r] * x[m];
            *(v4u *)(out + (size_t)r * C + j) = acc;
        }
        for (int r = 0; r < 3; ++r) {
            v4 acc = Pa[r] * x[0];
            for (int m = 1; m < 8; ++m)
                acc += Pa[m * 3 + r] * x[m];
            *(v4u *)(po + (size_t)r * C + j) = acc;
        }
    }
    for (; j < c; ++j) { /* the last columns, one at a time */
        double x[8];
        for (int m = 0; m < 8; ++m)
            x[m] = in[(size_t)m * C + j];
        for (int r = 0; r < 8; ++r)
            out[(size_t)r * C + j] = dot8(A + r, 8, x);
        for (int r = 0; r < 3; ++r)
            po[(size_t)r * C + j] = dot8(Pa + r, 3, x);
    }
}

/* Row o of stage k's block, its product done: the offset added, the inputs' columns of stage k
 * set from the column-major block M (ld rows, the row's entry first), Phi's columns copied
 * (unless ph is NULL). */
static void finish_row(double *restrict o, double offset, const double *restrict M, int ld,
                       const int *restrict fr, int mf, int c, double *restrict ph)
{
    o[0] += offset;
    for (int j = 0; j < mf; ++j)
        o[c + j] = M[fr[j] * ld];
    if (ph)
        for (int j = 0; j < 8; ++j)
            ph[j] = o[1 + j];
}

/* finish_row when the step's input is the actual twist ua = G U + f (a response model): the
 * row of M times stage k's row block of G, gk (H mf: [j mf + a] = g_a(k - j), j <= k), on the
 * inputs' columns of stages 0..k (the product left the earlier ones, this one is set), and
 * times f_k (mf) on the offset. */
static void finish_row_response(double *restrict o, double offset, const double *restrict M, int ld,
                                const int *restrict fr, int mf, int c, double *restrict ph,
                                const double *restrict gk, const double *restrict fk)
{
    double m[mf];
    for (int a = 0; a < mf; ++a)
        m[a] = M[fr[a] * ld];
    for (int a = 0; a < mf; ++a)
        offset += m[a] * fk[a];
    o[0] += offset;
    for (int j = 9; j < c; j += mf)
        for (int a = 0; a < mf; ++a)
            o[j + a] += m[a] * gk[j - 9 + a];
    for (int a = 0; a < mf; ++a)
        o[c + a] = m[a] * gk[c - 9 + a];
    if (ph)
        for (int j = 0; j < 8; ++j)
            ph[j] = o[1 + j];
}

/* The recursion e_{k+1} = Ae_k e_k + Be_k u_k + ce_k on [s_k | Phi_k | S_k] (aug, row-major
 * (n, H+1, 8, C), C = 9 + H mf; stage 0 holds [e_0 | I | 0]) and the positions
 * p_{k+1} = Pa_k e_k + Pb_k u_k + pc_k on the same columns (pos, (n, H, 3, C)), as
 * CondensedBackend._condense_numpy. The linearisation is CasADi's memory: per point (vehicle
 * i, stage k; p = i H + k) column-major blocks Ae 8x8, Be 8x6, ce 8, Pa 3x8, Pb 3x6, pc 3; fr
 * (mf) are Be's and Pb's columns that are inputs. Columns past stage k's inputs are never
 * written: they stay the zeros they were allocated as. Ae's upper-right quarter is zero (a
 * product of DQ multiplication matrices) and is skipped when it is. reach[i] = max_k |T_k|_F,
 * T the positions' input columns; phi (n, 11 H, 8) the Phi_k of the states, then of the
 * positions, contiguous for the feedback's one product. And, while S_k's rows are at hand (a
 * pass over S less: at 6 vehicles S is 345 KB, a pass ~15 us), KroneckerSystem's column
 * statistics of S weighted by wroot (H, the stage weights' square roots): ss (n, nb) each
 * vehicle's column sums of squares and sbar (8H, nb) the mean over vehicles (column_spread
 * gives the rest). Without with_phi (a whole tick: the feedback is at the pose prepared
 * around) Phi's columns are neither computed nor copied: a fifth of the products. With gt
 * (n, H, H mf) and fv (n, H, mf) not NULL the input is the actual twist G U + f of a response
 * model (finish_row_response; G per vehicle, gt's [i, k] its stage-k row block per axis). */
void condense(int n, int H, int mf, const int *restrict fr, int C,
              const double *restrict ae, const double *restrict be, const double *restrict ce,
              const double *restrict pa, const double *restrict pb, const double *restrict pc,
              double *restrict aug, double *restrict pos, double *restrict reach,
              double *restrict phi, const double *restrict wroot, double *restrict ss,
              double *restrict sbar, int with_phi, const double *restrict gt, const double *restrict fv)
{
    const int nb = H * mf;
    for (size_t q = 0; q < (size_t)8 * H * nb; ++q)
        sbar[q] = 0.0;
    for (size_t q = 0; q < (size_t)n * nb; ++q)
        ss[q] = 0.0;
    for (int i = 0; i < n; ++i) {
        double top = 0.0;
        for (int k = 0; k < H; ++k) {
            const size_t p = (size_t)i * H + k;
            const double *A = ae + 64 * p, *B = be + 48 * p, *Pa = pa + 24 * p, *Pb = pb + 18 * p;
            const double *in = aug + ((size_t)i * (H + 1) + k) * 8 * C;
            double *out = aug + ((size_t)i * (H + 1) + k + 1) * 8 * C;
            double *po = pos + p * 3 * C;
            const int c = 9 + k * mf;
            int tri = 1;
            for (int m = 4; m < 8; ++m)
                for (int r = 0; r < 4; ++r)
                    tri &= A[m * 8 + r] == 0.0;
            double *ph = NULL, *pp = NULL;
            if (with_phi) {
                product(A, Pa, in, C, c, out, po, tri);
                ph = phi + ((size_t)i * 11 * H + 8 * k) * 8;          /* Phi_k's rows */
                pp = phi + ((size_t)i * 11 * H + 8 * H + 3 * k) * 8;  /* the positions' */
            } else { /* the offset's column, then the inputs' */
                product(A, Pa, in, C, 1, out, po, tri);
                product(A, Pa, in + 9, C, c - 9, out + 9, po + 9, tri);
            }
            double *restrict si = ss + (size_t)i * nb;
            const double wk = wroot[k], w2 = wk * wk, wn = wk / n;
            for (int r = 0; r < 8; ++r) {
                double *o = out + (size_t)r * C;
                if (gt)
                    finish_row_response(o, ce[8 * p + r], B + r, 8, fr, mf, c, ph ? ph + 8 * r : NULL,
                                        gt + p * nb, fv + p * mf);
                else
                    finish_row(o, ce[8 * p + r], B + r, 8, fr, mf, c, ph ? ph + 8 * r : NULL);
                double *restrict b = sbar + ((size_t)8 * k + r) * nb;
                for (int j = 0; j < c + mf - 9; ++j) {
                    si[j] += w2 * o[9 + j] * o[9 + j];
                    b[j] += wn * o[9 + j];
                }
            }
            double t2 = 0.0;
            for (int r = 0; r < 3; ++r) {
                if (gt)
                    finish_row_response(po + (size_t)r * C, pc[3 * p + r], Pb + r, 3, fr, mf, c,
                                        pp ? pp + 8 * r : NULL, gt + p * nb, fv + p * mf);
                else
                    finish_row(po + (size_t)r * C, pc[3 * p + r], Pb + r, 3, fr, mf, c, pp ? pp + 8 * r : NULL);
                for (int j = 9; j < c + mf; ++j)
                    t2 += po[(size_t)r * C + j] * po[(size_t)r * C + j];
            }
            top = t2 > top ? t2 : top;
        }
        reach[i] = sqrt(top);
    }
}

/* For KroneckerSystem, after condense: s (n, 8H, nb = H mf) at strides (vs, rs) in doubles,
 * columns contiguous, block lower triangular (row block k's columns from (k+1) mf on are zero
 * and not read), sbar (8H, nb) its mean over vehicles: spread (n) |S_i - S_bar|_F^2. */
void column_spread(int n, int H, int mf, const double *restrict s, ptrdiff_t vs, ptrdiff_t rs,
                   const double *restrict sbar, double *restrict spread)
{
    const int nb = H * mf, R = 8 * H;
    double acc[nb]; /* per column: one running sum would be a chain of dependent adds */
    for (int i = 0; i < n; ++i) {
        for (int j = 0; j < nb; ++j)
            acc[j] = 0.0;
        for (int r = 0; r < R; ++r) {
            const double *restrict x = s + i * vs + r * rs;
            const double *restrict b = sbar + (size_t)r * nb;
            const int w = (r / 8 + 1) * mf;
            for (int j = 0; j < w; ++j)
                acc[j] += (x[j] - b[j]) * (x[j] - b[j]);
        }
        double d2 = 0.0;
        for (int j = 0; j < nb; ++j)
            d2 += acc[j];
        spread[i] = d2;
    }
}

/* The pair rows at the warm start (CondensedBackend._pair_normals and _rows): pair q =
 * (a, b, sign, bound) (pairs, P x 4) has at stage k the direction nh = d / sqrt(|d|^2 + 1e-12),
 * d = pb1[a,k] - pb1[b,k] (pb1, p: (n, H, 3)), and the row value sign nh.(p[a,k] - p[b,k]) -
 * bound; top[q] is its largest over the stages. Returns the first pair with a vehicle not in
 * [0, n) (nothing read for it or after it), else -1. */
int pair_rows(int n, int P, int H, const double *restrict pairs, const double *restrict pb1,
              const double *restrict p, double *restrict nh, double *restrict top)
{
    for (int q = 0; q < P; ++q) {
        const double ia = pairs[4 * q], ib = pairs[4 * q + 1];
        if (!(ia >= 0 && ia < n && ib >= 0 && ib < n))
            return q;
        const size_t a = (size_t)ia * H * 3, b = (size_t)ib * H * 3;
        const double sign = pairs[4 * q + 2], bound = pairs[4 * q + 3];
        double best = -INFINITY;
        for (int k = 0; k < H; ++k) {
            double d[3], len2 = 1e-12, v = 0.0;
            for (int x = 0; x < 3; ++x) {
                d[x] = pb1[a + 3 * k + x] - pb1[b + 3 * k + x];
                len2 += d[x] * d[x];
            }
            const double inv = 1.0 / sqrt(len2);
            double *o = nh + ((size_t)q * H + k) * 3;
            for (int x = 0; x < 3; ++x) {
                o[x] = d[x] * inv;
                v += o[x] * (p[a + 3 * k + x] - p[b + 3 * k + x]);
            }
            v = sign * v - bound;
            best = v > best ? v : best;
        }
        top[q] = best;
    }
    return -1;
}

/* The box rows at the positions p (n, H, 3) (CondensedBackend._box_values): face f is the row
 * sg[f] (p[i,k,ax[f]] - bd[f]) <= 0; top[i] is vehicle i's largest over stages and faces.
 * Returns the largest of all. */
double box_rows(int n, int H, int F, const int *restrict ax, const double *restrict sg,
                const double *restrict bd, const double *restrict p, double *restrict top)
{
    double peak = -INFINITY;
    for (int i = 0; i < n; ++i) {
        double best = -INFINITY;
        for (int k = 0; k < H; ++k) {
            const double *x = p + ((size_t)i * H + k) * 3;
            for (int f = 0; f < F; ++f) {
                const double v = sg[f] * (x[ax[f]] - bd[f]);
                best = v > best ? v : best;
            }
        }
        top[i] = best;
        peak = best > peak ? best : peak;
    }
    return peak;
}

/* a . b over m entries, in four running sums (one would be a chain of dependent adds) */
static double dot(const double *restrict a, const double *restrict b, size_t m)
{
    v4 acc4 = {0.0, 0.0, 0.0, 0.0};
    size_t j = 0;
    for (; j + 4 <= m; j += 4)
        acc4 += *(const v4u *)(a + j) * *(const v4u *)(b + j);
    double acc = (acc4[0] + acc4[1]) + (acc4[2] + acc4[3]);
    for (; j < m; ++j)
        acc += a[j] * b[j];
    return acc;
}

/* K v = 2 S^T (W kron I8) S v + 2 r v for one right-hand side (KroneckerSystem.matvec): s (n, 8H,
 * nb = H mf) at strides (vs, rs) in doubles, block lower triangular as in column_spread (its
 * zero half neither read nor multiplied); w2 = 2 W dense (n, n), its zeros skipped; v, out
 * (n, nb); y, z (n, 8H) workspace. */
void kron_matvec(int n, int H, int mf, const double *restrict s, ptrdiff_t vs, ptrdiff_t rs,
                 const double *restrict w2, double two_r, const double *restrict v,
                 double *restrict y, double *restrict z, double *restrict out)
{
    const int nb = H * mf, R = 8 * H;
    for (int i = 0; i < n; ++i)
        for (int r = 0; r < R; ++r) {
            const int w = (r / 8 + 1) * mf;
            y[(size_t)i * R + r] = dot(s + i * vs + r * rs, v + (size_t)i * nb, w);
        }
    for (size_t q = 0; q < (size_t)n * R; ++q)
        z[q] = 0.0;
    for (int i = 0; i < n; ++i)
        for (int l = 0; l < n; ++l) {
            const double c = w2[(size_t)i * n + l];
            if (c == 0.0)
                continue;
            for (int r = 0; r < R; ++r)
                z[(size_t)i * R + r] += c * y[(size_t)l * R + r];
        }
    for (int i = 0; i < n; ++i) {
        double *restrict o = out + (size_t)i * nb;
        const double *restrict vi = v + (size_t)i * nb;
        for (int j = 0; j < nb; ++j)
            o[j] = two_r * vi[j];
        for (int r = 0; r < R; ++r) {
            const double *restrict x = s + i * vs + r * rs;
            const double c = z[(size_t)i * R + r];
            const int w = (r / 8 + 1) * mf;
            for (int j = 0; j < w; ++j)
                o[j] += x[j] * c;
        }
    }
}

/* The condensed rows at inputs x (n, nb = H mf): out[i ovs + r] = row[0] + row[9:] . x_i for the
 * rows of base (n vehicles at stride vs, H rb rows at stride rs, in doubles: the workspace's
 * offset column, then Phi's, then the inputs'), row r of stage block k reading its (k+1) mf
 * leading input columns (the others are zero): the states' errors (rb = 8) or the positions
 * (rb = 3). */
void offset_matvec(int n, int H, int mf, int rb, const double *restrict base, ptrdiff_t vs,
                   ptrdiff_t rs, const double *restrict x, double *restrict out, ptrdiff_t ovs)
{
    const int nb = H * mf, R = rb * H;
    for (int i = 0; i < n; ++i)
        for (int r = 0; r < R; ++r) {
            const double *row = base + i * vs + r * rs;
            out[i * ovs + r] = row[0] + dot(row + 9, x + (size_t)i * nb, (r / rb + 1) * mf);
        }
}

/* z = (V_W kron V_S) diag(scale) (V_W kron V_S)^T v (KroneckerSystem._precondition) for v, z
 * (n, nb): vw (n, n), vs and vst = vs^T (nb, nb), scale (n, nb), all row-major; y1, y2 (n, nb)
 * workspace. Every inner loop runs along a row. */
static void kron_precondition(int n, int nb, const double *restrict vw, const double *restrict vs,
                              const double *restrict vst, const double *restrict scale,
                              const double *restrict v, double *restrict y1, double *restrict y2,
                              double *restrict z)
{
    const size_t m = (size_t)n * nb;
    for (size_t q = 0; q < m; ++q)
        y1[q] = y2[q] = z[q] = 0.0;
    for (int i = 0; i < n; ++i) /* y1 = V_W^T v */
        for (int a = 0; a < n; ++a) {
            const double c = vw[(size_t)i * n + a];
            for (int j = 0; j < nb; ++j)
                y1[(size_t)a * nb + j] += c * v[(size_t)i * nb + j];
        }
    for (int a = 0; a < n; ++a) { /* y2 = (y1 V_S) scale */
        double *restrict o = y2 + (size_t)a * nb;
        for (int j = 0; j < nb; ++j) {
            const double c = y1[(size_t)a * nb + j];
            for (int k = 0; k < nb; ++k)
                o[k] += c * vs[(size_t)j * nb + k];
        }
        for (int k = 0; k < nb; ++k)
            o[k] *= scale[(size_t)a * nb + k];
    }
    for (size_t q = 0; q < m; ++q)
        y1[q] = 0.0;
    for (int a = 0; a < n; ++a) { /* y1 = y2 V_S^T */
        double *restrict o = y1 + (size_t)a * nb;
        for (int k = 0; k < nb; ++k) {
            const double c = y2[(size_t)a * nb + k];
            for (int j = 0; j < nb; ++j)
                o[j] += c * vst[(size_t)k * nb + j];
        }
    }
    for (int i = 0; i < n; ++i) /* z = V_W y1 */
        for (int a = 0; a < n; ++a) {
            const double c = vw[(size_t)i * n + a];
            for (int j = 0; j < nb; ++j)
                z[(size_t)i * nb + j] += c * y1[(size_t)a * nb + j];
        }
}

/* KroneckerSystem.solve's preconditioned CG with every variable free and no rows, in one call:
 * K x = b from x = 0 (K v by kron_matvec, the preconditioner by kron_precondition), until
 * |r|^2 <= max(tol2 max(|b|^2, 1e-300), floor) (KroneckerSystem's test) or max_iter
 * iterations. Writes x and K x (n, nb); work holds 6 n nb + 2 n 8H doubles. Returns the
 * iterations. */
int kron_pcg(int n, int H, int mf, const double *restrict s, ptrdiff_t vs, ptrdiff_t rs,
             const double *restrict w2, double two_r, const double *restrict vw,
             const double *restrict vsb, const double *restrict vst, const double *restrict scale,
             const double *restrict b, double tol2, double floor, int max_iter, double *restrict x,
             double *restrict kx, double *restrict work)
{
    const int nb = H * mf;
    const size_t m = (size_t)n * nb;
    double *res = work, *z = work + m, *p = work + 2 * m, *kp = work + 3 * m, *y1 = work + 4 * m,
           *y2 = work + 5 * m, *my = work + 6 * m, *mz = my + (size_t)n * 8 * H;
    for (size_t q = 0; q < m; ++q) {
        x[q] = kx[q] = 0.0;
        res[q] = b[q];
    }
    double rr = dot(res, res, m), rz = 1.0;
    const double stop = fmax(tol2 * fmax(rr, 1e-300), floor);
    int it = 0;
    while (it < max_iter && rr > stop) {
        kron_precondition(n, nb, vw, vsb, vst, scale, res, y1, y2, z);
        const double rz_new = dot(res, z, m), beta = it ? rz_new / (rz > 1e-300 ? rz : 1e-300) : 0.0;
        for (size_t q = 0; q < m; ++q)
            p[q] = it ? z[q] + beta * p[q] : z[q];
        rz = rz_new;
        ++it;
        kron_matvec(n, H, mf, s, vs, rs, w2, two_r, p, my, mz, kp);
        const double pkp = dot(p, kp, m), alpha = rz / (pkp > 1e-300 ? pkp : 1e-300);
        for (size_t q = 0; q < m; ++q) {
            x[q] += alpha * p[q];
            kx[q] += alpha * kp[q];
            res[q] -= alpha * kp[q];
        }
        rr = dot(res, res, m);
    }
    return it;
}

/* Block Jacobi for K_FF (KroneckerSystem's preconditioner when the vehicles are unlike): vehicle
 * i's block (blocks + i nb^2, nb x nb row-major, symmetric positive definite) restricted to its
 * free variables (free[i nb + j] != 0), Cholesky-factored in their order: idx[i nb ...] lists
 * them, nf[i] counts them, the lower factor's row a is L[i nb^2 + a nb ...] (its 1 / diagonal in
 * dinv[i nb + a]). Only the nredo vehicles listed in redo are factored, and only their free part
 * costs: in a formation change about a third of the inputs sit at a bound (LAPACK's inverse of
 * every whole block took 5 ms at 50 vehicles). Returns the first vehicle whose block is not
 * positive definite, or -1. */
int block_factor(int nb, const double *restrict blocks, const unsigned char *restrict free,
                 const int *restrict redo, int nredo, double *restrict L, double *restrict dinv,
                 int *restrict idx, int *restrict nf)
{
    for (int r = 0; r < nredo; ++r) {
        const int i = redo[r];
        const double *restrict B = blocks + (size_t)i * nb * nb;
        int *restrict ix = idx + (size_t)i * nb;
        double *restrict Li = L + (size_t)i * nb * nb, *restrict di = dinv + (size_t)i * nb;
        int m = 0;
        for (int j = 0; j < nb; ++j)
            if (free[(size_t)i * nb + j])
                ix[m++] = j;
        nf[i] = m;
        for (int a = 0; a < m; ++a) { /* row a of L from the rows above it (Cholesky-Banachiewicz) */
            const double *restrict Ba = B + (size_t)ix[a] * nb;
            double *restrict La = Li + (size_t)a * nb;
            for (int b = 0; b < a; ++b)
                La[b] = (Ba[ix[b]] - dot(La, Li + (size_t)b * nb, b)) * di[b];
            const double d = Ba[ix[a]] - dot(La, La, a);
            if (!(d > 0.0))
                return i;
            La[a] = sqrt(d);
            di[a] = 1.0 / La[a];
        }
    }
    return -1;
}

/* out = M^-1 v for v, out (n, nb, k) row-major, M block_factor's blocks: zero off each vehicle's
 * free variables. work holds nb doubles. */
void block_solve(int n, int nb, int k, const double *restrict L, const double *restrict dinv,
                 const int *restrict idx, const int *restrict nf, const double *restrict v,
                 double *restrict out, double *restrict work)
{
    for (size_t q = 0; q < (size_t)n * nb * k; ++q)
        out[q] = 0.0;
    for (int i = 0; i < n; ++i) {
        const double *restrict Li = L + (size_t)i * nb * nb, *restrict di = dinv + (size_t)i * nb;
        const int *restrict ix = idx + (size_t)i * nb;
        const int m = nf[i];
        const double *restrict vi = v + (size_t)i * nb * k;
        double *restrict oi = out + (size_t)i * nb * k;
        for (int c = 0; c < k; ++c) {
            for (int a = 0; a < m; ++a) /* L y = v_F */
                work[a] = (vi[(size_t)ix[a] * k + c] - dot(Li + (size_t)a * nb, work, a)) * di[a];
            for (int a = m - 1; a >= 0; --a) { /* L^T x = y, along L's rows */
                const double xa = work[a] * di[a];
                const double *restrict La = Li + (size_t)a * nb;
                work[a] = xa;
                for (int b = 0; b < a; ++b)
                    work[b] -= La[b] * xa;
            }
            for (int a = 0; a < m; ++a)
                oi[(size_t)ix[a] * k + c] = work[a];
        }
    }
}
