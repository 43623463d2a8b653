/*
 * cpi-cl refocusing kernels (OpenCL C 1.2, float32 only, no images, no fp64).
 *
 * A 4D refocus is two sparse contractions (cpi-notes Sec. 4), with gamma in its native layout
 * gamma[ya, xa, yb, xb] (row-major):
 *
 *   stage 1  contract_pairs:  H[r, xa * P + xb] = sum_k w_k gamma[base_k + xa * stride_xa + xb]
 *            r runs over the output rows y of every plane in a batch; k over the non-zeros of the
 *            y-axis operator of row r; base_k = ya_k * stride_ya + yb_k * P addresses the
 *            (ya, yb) slab. On the device gamma's xb rows are padded with zeros to a pitch P that
 *            is a multiple of BLOCK (95 -> 96 at the CLM size), so every load is a whole,
 *            64-byte aligned float16 and no work-item needs a tail (buffers are aligned to
 *            CL_DEVICE_MEM_BASE_ADDR_ALIGN; below 512 bits the host defines UNALIGNED_BUFFERS).
 *   stage 2  gather_rows:     image[y, x] = sum_k w_k H[h_row(y), col_k]
 *            k over the non-zeros of the x-axis operator of output column x, col_k = xa * P + xb.
 *            A 2D gamma[xa, xb] is refocused by stage 2 alone with H = gamma (one row).
 *
 * Work sizes (chosen on the host, see cpi_cl/engines/opencl.py):
 *   contract_pairs: global (rows padded to LOCAL_ROWS, n_xa, P / BLOCK),
 *                   local (LOCAL_ROWS, 1, 1). Work-groups are walked with dimension 0 fastest, so
 *                   consecutive groups share one (xa, xb-block) column block of every slab and it
 *                   stays in cache while all rows consume it. The k loop length differs per row,
 *                   so SIMD comes from the explicit float16 vectors, not from across work-items.
 *   contract_pairs_lanes: the same contraction for GPUs, one column per work-item (below).
 *   gather_rows:    global (n_x padded, n_y), any local size; one output pixel per work-item.
 *
 * Compile-time options: NV (float16 vectors per work-item, BLOCK = 16 * NV), and
 * MASK_FROM_RANKS, which makes stage 1 contract the aperture mask instead of gamma: the value at
 * (slab k, column c) is 1 when rank_k < threshold[c] (ranks and thresholds built on the host in
 * float64 so that the disk test is exact), and gamma is not read.
 * INDEX_T (default int; long when a gamma buffer has 2^31 elements or more): the type of the
 * stage-1 gamma offsets base[k] and of the stage-2 columns col[k]. Every other product that can
 * pass 2^31 (xa * stride_xa, r * row length, output offsets) is computed in size_t.
 * ACCUMULATE: the kernels add to out instead of storing (stage 1 summed over slabs of gamma
 * along axis 0, stage 2 summed over slabs; the host zeroes out first).
 * GAMMA_OFFSET (tests only): the host added this many floats to every stage-1 offset, the
 * kernel takes them off the gamma pointer again, so offsets past 2^31 are exercised on a small
 * buffer (tests/test_engine_operator.py).
 */

#ifndef INDEX_T
#define INDEX_T int
#endif

#ifndef NV
#define NV 2
#endif
#define BLOCK (16 * NV)

/* EACH_V(X) expands X(0) ... X(NV - 1): one named float16 accumulator per vector, so that
 * they live in registers (no private arrays). */
#if NV == 1
#define EACH_V(X) X(0)
#elif NV == 2
#define EACH_V(X) X(0) X(1)
#elif NV == 3
#define EACH_V(X) X(0) X(1) X(2)
#elif NV == 4
#define EACH_V(X) X(0) X(1) X(2) X(3)
#elif NV == 6
#define EACH_V(X) X(0) X(1) X(2) X(3) X(4) X(5)
#elif NV == 8
#define EACH_V(X) X(0) X(1) X(2) X(3) X(4) X(5) X(6) X(7)
#else
#error "NV must be 1, 2, 3, 4, 6 or 8"
#endif

/* Plain vector loads/stores through aligned float16 pointers and plain multiply-adds, not
 * vload16/vstore16/fma: PoCL 3.0 (the PyPI binary distribution) does not inline those builtins,
 * and a call per vector made the inner loop ~10x slower. Every pointer below is 64-byte aligned
 * because the xb pitch, all strides and the block starts are multiples of 16 floats. */
#ifdef UNALIGNED_BUFFERS /* a device whose buffers are not 64-byte aligned: use vloadn */
#define LOAD_G(v) vload16(v, (__global const float *)g)
#define LOAD_THR(v) vload16(v, threshold + c0)
#ifdef ACCUMULATE
#define STORE(v) vstore16(vload16(v, (__global float *)o) + acc##v, v, (__global float *)o);
#else
#define STORE(v) vstore16(acc##v, v, (__global float *)o);
#endif
#else
#define LOAD_G(v) g[v]
#define LOAD_THR(v) ((__global const int16 *)(threshold + c0))[v]
#ifdef ACCUMULATE
#define STORE(v) o[v] += acc##v;
#else
#define STORE(v) o[v] = acc##v;
#endif
#endif
#define DECLARE(v) float16 acc##v = (float16)(0.0f);
#define DECLARE_THR(v) const int16 thr##v = LOAD_THR(v);
#define ADD_GAMMA(v) acc##v += w * LOAD_G(v);
#define ADD_MASK(v) acc##v += (rank < thr##v) ? w : (float16)(0.0f);

__kernel void contract_pairs(const int n_rows, const int row0, const int xb_pitch,
                             const int stride_xa, __global const int *row_order,
                             __global const int *row_ptr,
                             __global const INDEX_T *base, __global const float *weight,
                             __global const float *gamma, __global const int *threshold,
                             __global float *out)
{
    if (get_global_id(0) >= n_rows)
        return;
    const int r = row_order[get_global_id(0)];
    const int xa = get_global_id(1);
    const int xb0 = get_global_id(2) * BLOCK;
    const int k0 = row_ptr[row0 + r];
    const int k1 = row_ptr[row0 + r + 1];
    const int c0 = xa * xb_pitch + xb0;
    __global float16 *o =
        (__global float16 *)(out + (size_t)r * (size_t)(get_global_size(1) * xb_pitch) + c0);

    EACH_V(DECLARE)
#ifdef MASK_FROM_RANKS
    EACH_V(DECLARE_THR)
    for (int k = k0; k < k1; ++k) {
        const float16 w = (float16)(weight[k]);
        const int16 rank = (int16)(base[k]);
        EACH_V(ADD_MASK)
    }
#else
    __global const float *g0 = gamma + (size_t)xa * (size_t)stride_xa + xb0;
#ifdef GAMMA_OFFSET
    g0 -= (size_t)GAMMA_OFFSET;
#endif
    for (int k = k0; k < k1; ++k) {
        const float16 w = (float16)(weight[k]);
        __global const float16 *g = (__global const float16 *)(g0 + base[k]);
        EACH_V(ADD_GAMMA)
    }
#endif
    EACH_V(STORE)
}

/* Stage 1 for GPUs: one output column per work-item, a work-group spans LANES consecutive
 * columns of one row, so the gamma loads of a work-group are coalesced and the loop over the
 * row's non-zeros is uniform across it. Global (n_cols padded to LANES, n_rows), local
 * (LANES, 1). Same inputs and output as contract_pairs. */
__kernel void contract_pairs_lanes(const int n_rows, const int row0, const int xb_pitch,
                                   const int stride_xa, const int n_cols,
                                   __global const int *row_order, __global const int *row_ptr,
                                   __global const INDEX_T *base, __global const float *weight,
                                   __global const float *gamma, __global const int *threshold,
                                   __global float *out)
{
    const int c = get_global_id(0);
    if (c >= n_cols || get_global_id(1) >= n_rows)
        return;
    const int r = row_order[get_global_id(1)];
    const int k0 = row_ptr[row0 + r];
    const int k1 = row_ptr[row0 + r + 1];
    const int xa = c / xb_pitch;
    float acc = 0.0f;
#ifdef MASK_FROM_RANKS
    const int thr = threshold[c];
    for (int k = k0; k < k1; ++k)
        acc += (base[k] < thr) ? weight[k] : 0.0f;
#else
    __global const float *g0 = gamma + (size_t)xa * (size_t)stride_xa + (c - xa * xb_pitch);
#ifdef GAMMA_OFFSET
    g0 -= (size_t)GAMMA_OFFSET;
#endif
    for (int k = k0; k < k1; ++k)
        acc += weight[k] * g0[base[k]];
#endif
#ifdef ACCUMULATE
    out[(size_t)r * (size_t)n_cols + c] += acc;
#else
    out[(size_t)r * (size_t)n_cols + c] = acc;
#endif
}

/* Stage 2: each work-item computes output column x for GATHER_ROWS consecutive rows y, so every
 * (weight, column) pair loaded from the x operator feeds GATHER_ROWS independent sums. Rows past
 * n_y re-read the last row (no branch in the loop) and are not stored.
 * Global (n_x padded, ceil(n_y / GATHER_ROWS)). */
#ifndef GATHER_ROWS
#define GATHER_ROWS 8
#endif

__kernel void gather_rows(const int n_x, const int n_y, const int row0,
                          __global const int *row_ptr, __global const INDEX_T *col,
                          __global const float *weight, __global const float *h,
                          const int h_row0, const int h_stride, __global float *out,
                          const int out0)
{
    const int x = get_global_id(0);
    const int y0 = get_global_id(1) * GATHER_ROWS;
    if (x >= n_x || y0 >= n_y)
        return;
    __global const float *hr[GATHER_ROWS];
    float acc[GATHER_ROWS];
    for (int j = 0; j < GATHER_ROWS; ++j) {
        hr[j] = h + (size_t)(h_row0 + min(y0 + j, n_y - 1)) * (size_t)h_stride;
        acc[j] = 0.0f;
    }
    const int k0 = row_ptr[row0 + x];
    const int k1 = row_ptr[row0 + x + 1];
    for (int k = k0; k < k1; ++k) {
        const float w = weight[k];
        const INDEX_T c = col[k];
        for (int j = 0; j < GATHER_ROWS; ++j)
            acc[j] += w * hr[j][c];
    }
    __global float *o = out + (size_t)out0 + (size_t)y0 * (size_t)n_x + x;
    for (int j = 0; j < GATHER_ROWS && y0 + j < n_y; ++j)
#ifdef ACCUMULATE
        o[(size_t)j * (size_t)n_x] += acc[j];
#else
        o[(size_t)j * (size_t)n_x] = acc[j];
#endif
}
