/* Exact co-occurrence counts of 1-bit frames: C[pa, pb] += sum_w popcount(A[pa, w] & B[pb, w]).
 *
 * Packing (cpi_cl/correlation/binary.py packs on the host): frames along bits. Word w of pixel p
 * holds frames 64 w .. 64 w + 63 (bit j, of value 2^j, = frame 64 w + j), so one AND of two words
 * is 64 frame products a_t b_t and one popcount sums them. Frames past the end of a block are
 * zero bits, which add nothing to any count: blocks of any length merge exactly.
 *
 * Two product kernels (OpenCL C 1.2; every size a -D option so the compiler unrolls the tile):
 *
 *  cooc_vec    CPU devices (PoCL, Intel CPU runtime). Pixel-major words A[pa][ldw], B[pb][ldw]:
 *              a work-item owns a TA x TB tile of pixel pairs and walks the words in VW-wide
 *              vectors (ulongVW: 8 x 64 bits = one AVX-512 register), so each step is TA + TB
 *              vector loads for TA * TB vector AND + bit counts: the count of the tile stays in
 *              registers, no local memory, no barriers (a CPU's caches do the staging; on
 *              PoCL the host launches it over bands of B's columns that fit a core's L2). The
 *              bit count is the SWAR one written out (SWAR=1: shifts, masks, adds on whole
 *              vectors) with byte-wide partial sums widened only every FLUSH steps, and
 *              CSA_LEVELS (default 2)
 *              levels of Harley-Seal carry-save adders fold 2^CSA_LEVELS ANDs into one word of
 *              that weight before it is counted (about 8 instead of 12 vector operations per
 *              word). The builtin popcount (SWAR=0) is what PoCL 3.0 lowers to a nibble table
 *              plus a horizontal add per word, on 256-bit halves: about half the rate.
 *
 *  cooc_tiled  GPUs. Word-major words A[w][lda], B[w][ldb] (consecutive pixels adjacent: the
 *              loads of a work-group are coalesced): an LX x LY work-group owns a (TA LY) x
 *              (TB LX) block of C, stages KW words of its A rows and B columns in local memory
 *              per step, and each work-item accumulates a TA x TB register tile with the builtin
 *              popcount (a native instruction on GPUs). Its rows and columns are strided by LY
 *              and LX, so the local reads of a wavefront hit distinct banks. WORD_T is ulong
 *              (64 frames per word) or uint (32: the same packing read as 32-bit halves).
 *
 * Accumulators are uint32 on the device: exact while the counts are below 2^32, i.e. for fewer
 * than 4 294 967 296 frames between two host merges (the host adds the device counts into int64,
 * exact to 2^63 frames). Inside cooc_vec each step adds at most 8 to a byte of the partial sums
 * (the bit count of one word of weight 2^CSA_LEVELS), so FLUSH <= 31 steps (31 * 8 = 248 < 256)
 * keeps them exact; the 16-bit widening holds 2 * 248 = 496 and the four fields of a lane at
 * most 1984 < 2^16; the lane totals are ulong (the weights are applied after the widening).
 */

#ifndef TA
#define TA 4
#endif
#ifndef WORD_T
#define WORD_T ulong
#endif
#ifndef TB
#define TB 4
#endif

#define M1 0x5555555555555555UL
#define M2 0x3333333333333333UL
#define M4 0x0f0f0f0f0f0f0f0fUL
#define M8 0x00ff00ff00ff00ffUL

/* ------------------------------------------------------------------------------------------ */
/* per-pixel counts: out[p] += sum_w popcount(words[p * sp + w * sw]), w < n_words (WORD_T: */
/* the product kernel's word type, ulong unless -DWORD_T=uint)                                 */
/* ------------------------------------------------------------------------------------------ */
__kernel void pixel_counts(__global const WORD_T *words, const int n_pix, const int n_words,
                           const int sp, const int sw, __global uint *out)
{
    const int p = get_global_id(0);
    if (p >= n_pix) return;
    uint c = 0;
    for (int w = 0; w < n_words; ++w)
        c += (uint)popcount(words[(size_t)p * sp + (size_t)w * sw]);
    out[p] += c;
}

/* ------------------------------------------------------------------------------------------ */
/* CPU product                                                                                 */
/* ------------------------------------------------------------------------------------------ */
#ifdef VW

#if VW == 16
#define VT ulong16
#define VLOAD vload16
#elif VW == 8
#define VT ulong8
#define VLOAD vload8
#elif VW == 4
#define VT ulong4
#define VLOAD vload4
#elif VW == 2
#define VT ulong2
#define VLOAD vload2
#else
#error "VW must be 2, 4, 8 or 16"
#endif

#ifndef FLUSH
#define FLUSH 31
#endif
#ifndef SWAR
#define SWAR 1
#endif

/* byte-wide bit counts of x: each byte of the result is the popcount of that byte (<= 8) */
inline VT count_bytes(VT x)
{
    x = x - ((x >> (VT)1) & (VT)M1);
    x = (x & (VT)M2) + ((x >> (VT)2) & (VT)M2);
    return (x + (x >> (VT)4)) & (VT)M4;
}

/* the sum of the byte fields of each lane (bytes <= 248): two widening steps, then the low
 * 16 bits */
inline VT widen_bytes(VT b)
{
    VT y = (b & (VT)M8) + ((b >> (VT)8) & (VT)M8);
    y = y + (y >> (VT)16);
    y = y + (y >> (VT)32);
    return y & (VT)0xffffUL;
}

/* carry-save adder: (hi, lo) = a + b + c bitwise, hi of weight 2 */
#define CSA(hi, lo, a, b, c) { VT u_ = (a) ^ (b); hi = ((a) & (b)) | (u_ & (c)); lo = u_ ^ (c); }

#ifndef CSA_LEVELS
#define CSA_LEVELS 0
#endif
#define STEP (1 << CSA_LEVELS) /* vectors per inner step */

/* global size (ceil((rows_b - b0) / TB), ceil(rows_a / TA)) or more; A, B pixel-major with ldw
 * words per pixel (ldw a multiple of VW * STEP), n_vec = words used / VW (a multiple of STEP);
 * rows a0 .. a0 + rows_a of A against columns b0 .. rows_b - 1 of B (rows_b: the end of the
 * band) are added into C[rows_a][ldc]. CSA_LEVELS 0: the byte counts of each AND are summed;
 * 1 or 2: Harley-Seal carry-save adders fold 2 or 4 ANDs into one word of weight 2 or 4
 * before it is counted (the carries of lower weight stay in registers until the end). */
__kernel void cooc_vec(const int n_vec, const int ldw,
                       __global const ulong *A, const int a0, const int rows_a,
                       __global const ulong *B, const int rows_b, const int b0,
                       __global uint *C, const int ldc)
{
    const int jb = b0 + get_global_id(0) * TB;
    const int ia = get_global_id(1) * TA;
    if (jb >= rows_b || ia >= rows_a) return;
    /* rows past the end read the last row again (their counts are not stored) */
    size_t ra[TA], rb[TB];
    for (int i = 0; i < TA; ++i) ra[i] = (size_t)(a0 + min(ia + i, rows_a - 1)) * ldw;
    for (int j = 0; j < TB; ++j) rb[j] = (size_t)min(jb + j, rows_b - 1) * ldw;

    VT total[TA][TB];
#if CSA_LEVELS >= 1
    VT ones[TA][TB];
#endif
#if CSA_LEVELS >= 2
    VT twos[TA][TB];
#endif
    for (int i = 0; i < TA; ++i)
        for (int j = 0; j < TB; ++j) {
            total[i][j] = (VT)0;
#if CSA_LEVELS >= 1
            ones[i][j] = (VT)0;
#endif
#if CSA_LEVELS >= 2
            twos[i][j] = (VT)0;
#endif
        }

    for (int s0 = 0; s0 < n_vec; s0 += FLUSH * STEP) {
        const int s1 = min(s0 + FLUSH * STEP, n_vec);
#if SWAR
        VT part[TA][TB];
        for (int i = 0; i < TA; ++i)
            for (int j = 0; j < TB; ++j) part[i][j] = (VT)0;
#endif
        for (int s = s0; s < s1; s += STEP) {
#if CSA_LEVELS == 0
            VT a[TA], b[TB];
            for (int i = 0; i < TA; ++i) a[i] = VLOAD(0, A + ra[i] + (size_t)s * VW);
            for (int j = 0; j < TB; ++j) b[j] = VLOAD(0, B + rb[j] + (size_t)s * VW);
            for (int i = 0; i < TA; ++i)
                for (int j = 0; j < TB; ++j) {
#if SWAR
                    part[i][j] += count_bytes(a[i] & b[j]);
#else
                    total[i][j] += popcount(a[i] & b[j]);
#endif
                }
#else
            VT a0[TA], b0[TB], a1[TA], b1[TB];
            for (int i = 0; i < TA; ++i) a0[i] = VLOAD(0, A + ra[i] + (size_t)s * VW);
            for (int j = 0; j < TB; ++j) b0[j] = VLOAD(0, B + rb[j] + (size_t)s * VW);
            for (int i = 0; i < TA; ++i) a1[i] = VLOAD(0, A + ra[i] + (size_t)(s + 1) * VW);
            for (int j = 0; j < TB; ++j) b1[j] = VLOAD(0, B + rb[j] + (size_t)(s + 1) * VW);
#if CSA_LEVELS == 2
            VT a2[TA], b2[TB], a3[TA], b3[TB];
            for (int i = 0; i < TA; ++i) a2[i] = VLOAD(0, A + ra[i] + (size_t)(s + 2) * VW);
            for (int j = 0; j < TB; ++j) b2[j] = VLOAD(0, B + rb[j] + (size_t)(s + 2) * VW);
            for (int i = 0; i < TA; ++i) a3[i] = VLOAD(0, A + ra[i] + (size_t)(s + 3) * VW);
            for (int j = 0; j < TB; ++j) b3[j] = VLOAD(0, B + rb[j] + (size_t)(s + 3) * VW);
#endif
            for (int i = 0; i < TA; ++i)
                for (int j = 0; j < TB; ++j) {
                    VT t2a;
                    CSA(t2a, ones[i][j], ones[i][j], a0[i] & b0[j], a1[i] & b1[j]);
#if CSA_LEVELS == 1
                    part[i][j] += count_bytes(t2a); /* weight 2 */
#else
                    VT t2b, t4;
                    CSA(t2b, ones[i][j], ones[i][j], a2[i] & b2[j], a3[i] & b3[j]);
                    CSA(t4, twos[i][j], twos[i][j], t2a, t2b);
                    part[i][j] += count_bytes(t4); /* weight 4 */
#endif
                }
#endif
        }
#if SWAR
        for (int i = 0; i < TA; ++i)
            for (int j = 0; j < TB; ++j) total[i][j] += widen_bytes(part[i][j]);
#endif
    }

    for (int i = 0; i < TA; ++i) {
        if (ia + i >= rows_a) break;
        for (int j = 0; j < TB; ++j) {
            if (jb + j >= rows_b) break;
            VT t = total[i][j];
#if CSA_LEVELS == 1
            t = (t << (VT)1) + widen_bytes(count_bytes(ones[i][j]));
#elif CSA_LEVELS == 2
            t = (t << (VT)2) + (widen_bytes(count_bytes(twos[i][j])) << (VT)1)
                + widen_bytes(count_bytes(ones[i][j]));
#endif
#if VW == 16
            ulong8 h8 = t.lo + t.hi;
            ulong4 h4 = h8.lo + h8.hi;
#elif VW == 8
            ulong4 h4 = t.lo + t.hi;
#elif VW == 4
            ulong4 h4 = t;
#endif
#if VW >= 4
            ulong2 h2 = h4.lo + h4.hi;
#else
            ulong2 h2 = t;
#endif
            C[(size_t)(ia + i) * ldc + jb + j] += (uint)(h2.s0 + h2.s1);
        }
    }
}
#endif /* VW */

/* ------------------------------------------------------------------------------------------ */
/* GPU product                                                                                 */
/* ------------------------------------------------------------------------------------------ */
#ifdef LX

#ifndef KW
#define KW 16
#endif
#define BA (TA * LY) /* rows of C per work-group */
#define BB (TB * LX) /* columns of C per work-group */

/* global size (ldb / TB, lda / TA), local (LX, LY); A[k_words][lda], B[k_words][ldb] word-major,
 * lda a multiple of BA, ldb of BB, k_words of KW (zero words past the frames); the work-group
 * adds rows [a0, a0 + rows) of the full C (rows a multiple of BA) into C[rows][ldc] */
__kernel __attribute__((reqd_work_group_size(LX, LY, 1)))
void cooc_tiled(const int k_words, const int lda, const int a0,
                __global const WORD_T *A, const int ldb, __global const WORD_T *B,
                __global uint *C, const int ldc)
{
    __local WORD_T la[KW][BA];
    __local WORD_T lb[KW][BB];
    const int lx = get_local_id(0), ly = get_local_id(1);
    const int col0 = get_group_id(0) * BB;
    const int row0 = get_group_id(1) * BA; /* within the band */
    const int lid = ly * LX + lx;

    uint acc[TA][TB];
    for (int i = 0; i < TA; ++i)
        for (int j = 0; j < TB; ++j) acc[i][j] = 0;

    for (int k0 = 0; k0 < k_words; k0 += KW) {
        for (int e = lid; e < KW * BA; e += LX * LY) {
            const int k = e / BA, r = e - k * BA;
            la[k][r] = A[(size_t)(k0 + k) * lda + a0 + row0 + r];
        }
        for (int e = lid; e < KW * BB; e += LX * LY) {
            const int k = e / BB, c = e - k * BB;
            lb[k][c] = B[(size_t)(k0 + k) * ldb + col0 + c];
        }
        barrier(CLK_LOCAL_MEM_FENCE);
        for (int k = 0; k < KW; ++k) {
            WORD_T a[TA], b[TB];
            for (int i = 0; i < TA; ++i) a[i] = la[k][ly + i * LY];
            for (int j = 0; j < TB; ++j) b[j] = lb[k][lx + j * LX];
            for (int i = 0; i < TA; ++i)
                for (int j = 0; j < TB; ++j) acc[i][j] += (uint)popcount(a[i] & b[j]);
        }
        barrier(CLK_LOCAL_MEM_FENCE);
    }
    for (int i = 0; i < TA; ++i)
        for (int j = 0; j < TB; ++j)
            C[(size_t)(row0 + ly + i * LY) * ldc + col0 + lx + j * LX] += acc[i][j];
}
#endif /* LX */
