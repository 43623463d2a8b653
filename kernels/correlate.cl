/*
 * cpi-cl correlation kernels (OpenCL C 1.2, float32 arithmetic only, no fp64).
 *
 * Gamma is accumulated as the centred co-moment M[i, j] += sum_k XA[k, i] * XB[k, j] over
 * chunks of frames (cpi_cl/correlation/moments.py has the algebra), in two steps per chunk:
 *
 *   prepare_frames        raw frames -> X[k, p] = scale * blocksum(frame k)[p] - shift[p]
 *                         The raw chunk is uploaded as stored (RAW_T: uchar, ushort, float, or
 *                         bit-packed bytes with PACKED1) and converted here. Rows k >= n hold the
 *                         extra rank-1 rows (extra[k - n, p]), rows past n + n_extra and columns
 *                         past n_pix are zero, so padded sizes add nothing to M.
 *                         global (ld, k_pad), ld a multiple of 64, local (any power of two <= 64, 1).
 *                         Block sums of integer frames are exact (uint accumulator); they are
 *                         converted to float once.
 *
 *   accumulate_products   M[i, j] += sum_k XA[k, a_col0 + i] * XB[k, j] for one band of rows
 *                         of M (i < band rows). Tiled: each LX x LY work-group (-D, chosen on the
 *                         host within the kernel's work-group limit; 16 x 16 by default) computes
 *                         a (4 LY) x (4 LX) tile of M, each work-item a 4 x 4 block (rows
 *                         ty + LY r, columns tx + LX c, so loads and stores are consecutive along
 *                         tx), k in steps of 16 through local memory.
 *                         global (ldm / 4, band_rows / 4) with ldm, band_rows multiples of 64 and
 *                         k_pad a multiple of 16, LX and LY in {16, 8, 4}: no partial
 *                         work-groups, and the barriers are in a loop whose trip count is the
 *                         same for every work-item.
 *
 *   accumulate_products_vec   the same update for CPU devices (PoCL): no local memory and no
 *                         barriers (PoCL runs work-groups with barriers as separate loops and
 *                         spills the per-item accumulators: the tiled kernel runs at ~1 GFLOP/s
 *                         there). Each
 *                         work-item accumulates VEC_ROWS rows x 16 consecutive columns as float16
 *                         vectors over all k.
 *                         global (ldm / 16, band_rows / VEC_ROWS), any local size dividing it.
 *
 * Compile-time options: RAW_T (element type of the raw frames), ACC_T (its block-sum type: uint
 * for integers, float for float frames), LX and LY (work-group shape of accumulate_products),
 * UNALIGNED_BUFFERS (vload16/vstore16 in accumulate_products_vec, for devices whose buffers are
 * aligned to less than 64 bytes), PACKED1 (1-bit frames, 8 pixels per byte, MSB first,
 * rows padded to whole bytes; bit0 is the bit offset of the ROI's first pixel).
 */

#ifndef RAW_T
#define RAW_T ushort
#endif
#ifndef ACC_T
#define ACC_T uint
#endif

__kernel void prepare_frames(__global const RAW_T *raw, const int n, const int frame_stride,
                             const int row_stride, const int bit0, const int bw, const int by,
                             const int bx, const float scale, __global const float *shift,
                             __global const float *extra, const int n_extra, const int n_pix,
                             const int ld, __global float *out)
{
    const int p = get_global_id(0);
    const int k = get_global_id(1);
    float v = 0.0f;
    if (p < n_pix) {
        if (k < n) {
            const int yb = p / bw;
            const int xb = p - yb * bw;
            __global const RAW_T *f = raw + (size_t)k * (size_t)frame_stride;
            ACC_T s = 0;
            for (int dy = 0; dy < by; ++dy) {
                __global const RAW_T *row = f + (size_t)(yb * by + dy) * (size_t)row_stride;
                for (int dx = 0; dx < bx; ++dx) {
#ifdef PACKED1
                    const int bit = bit0 + xb * bx + dx;
                    s += (ACC_T)((row[bit >> 3] >> (7 - (bit & 7))) & 1);
#else
                    s += (ACC_T)row[xb * bx + dx];
#endif
                }
            }
            v = (float)s * scale - shift[p];
        } else if (k < n + n_extra) {
            v = extra[(size_t)(k - n) * (size_t)n_pix + p];
        }
    }
    out[(size_t)k * (size_t)ld + p] = v;
}

/* Work-group shape of accumulate_products, chosen on the host from the kernel's work-group
 * limit on the device (16 x 16 where 256 items fit, 16 x 8 at 128, 8 x 4 at 32, ...). */
#ifndef LX
#define LX 16
#endif
#ifndef LY
#define LY 16
#endif
#define RT 4             /* rows and columns of M per work-item */
#define TSX (LX * RT)    /* columns of the M tile of a work-group (divides 64) */
#define TSY (LY * RT)    /* rows of the M tile of a work-group (divides 64) */
#define TK 16            /* frames per step through local memory */

__kernel __attribute__((reqd_work_group_size(LX, LY, 1)))
void accumulate_products(const int k_pad, const int lda, const int a_col0,
                         __global const float *xa, const int ldb, __global const float *xb,
                         const int ldm, __global float *m)
{
    const int tx = get_local_id(0);
    const int ty = get_local_id(1);
    const int j0 = get_group_id(0) * TSX;
    const int i0 = get_group_id(1) * TSY;
    const int lid = ty * LX + tx;
    __local float as[TK][TSY];
    __local float bs[TK][TSX];
    float acc[RT][RT];
    for (int r = 0; r < RT; ++r)
        for (int c = 0; c < RT; ++c)
            acc[r][c] = 0.0f;

    for (int k0 = 0; k0 < k_pad; k0 += TK) {
        /* same trip counts for every work-item: TK * TSY and TK * TSX are multiples of LX * LY */
        for (int e = lid; e < TK * TSY; e += LX * LY) {
            const int kk = e / TSY;
            const int c = e - kk * TSY;
            as[kk][c] = xa[(size_t)(k0 + kk) * (size_t)lda + (size_t)(a_col0 + i0 + c)];
        }
        for (int e = lid; e < TK * TSX; e += LX * LY) {
            const int kk = e / TSX;
            const int c = e - kk * TSX;
            bs[kk][c] = xb[(size_t)(k0 + kk) * (size_t)ldb + (size_t)(j0 + c)];
        }
        barrier(CLK_LOCAL_MEM_FENCE);
        for (int kk = 0; kk < TK; ++kk) {
            float a[RT], b[RT];
            for (int r = 0; r < RT; ++r) {
                a[r] = as[kk][ty + LY * r];
                b[r] = bs[kk][tx + LX * r];
            }
            for (int r = 0; r < RT; ++r)
                for (int c = 0; c < RT; ++c)
                    acc[r][c] += a[r] * b[c];
        }
        barrier(CLK_LOCAL_MEM_FENCE);
    }
    for (int r = 0; r < RT; ++r) {
        __global float *mr = m + (size_t)(i0 + ty + LY * r) * (size_t)ldm + j0 + tx;
        for (int c = 0; c < RT; ++c)
            mr[LX * c] += acc[r][c];
    }
}

#define VEC_ROWS 8  /* rows of M per work-item of accumulate_products_vec */

__kernel void accumulate_products_vec(const int k_pad, const int lda, const int a_col0,
                                      __global const float *xa, const int ldb,
                                      __global const float *xb, const int ldm,
                                      __global float *m)
{
    const int j0 = get_global_id(0) * 16;
    const int i0 = get_global_id(1) * VEC_ROWS;
    float16 acc[VEC_ROWS];
    for (int r = 0; r < VEC_ROWS; ++r)
        acc[r] = (float16)(0.0f);
    /* Plain aligned float16 pointers and multiply-adds rather than vload16/vstore16/fma, which
     * PoCL 3.0 (PyPI) leaves as out-of-line calls. Aligned by construction: ldb, ldm and j0 are
     * multiples of 16 floats and buffers start on CL_DEVICE_MEM_BASE_ADDR_ALIGN; on a device
     * that aligns buffers to less than 64 bytes the host defines UNALIGNED_BUFFERS. */
    for (int k = 0; k < k_pad; ++k) {
        __global const float *bk = xb + (size_t)k * (size_t)ldb + j0;
#ifdef UNALIGNED_BUFFERS
        const float16 b = vload16(0, bk);
#else
        const float16 b = *(__global const float16 *)bk;
#endif
        __global const float *a = xa + (size_t)k * (size_t)lda + a_col0 + i0;
        for (int r = 0; r < VEC_ROWS; ++r)
            acc[r] += (float16)(a[r]) * b;
    }
    for (int r = 0; r < VEC_ROWS; ++r) {
        __global float *o = m + (size_t)(i0 + r) * (size_t)ldm + j0;
#ifdef UNALIGNED_BUFFERS
        vstore16(vload16(0, o) + acc[r], 0, o);
#else
        *(__global float16 *)o += acc[r];
#endif
    }
}

/* m[i] = 0 for i < n: initialises the co-moment bands. A kernel rather than
 * clEnqueueFillBuffer, whose writes Oclgrind does not track (its checked runs then report every
 * later read of M as uninitialised). Global (n padded to the local size), any local size. */
__kernel void zero_floats(const ulong n, __global float *m)
{
    const size_t i = get_global_id(0);
    if (i < n)
        m[i] = 0.0f;
}
