/*
 * cpi-cl device probe (OpenCL C 1.2, float32): is a device usable, and how fast is it?
 *
 * probe_contract is stage 1 of the refocus in miniature (kernels/refocus.cl, contract_pairs):
 *   out[r * C + c] = sum_k weight[r * K + k] * data[index[r * K + k] * C + c]
 * over R rows of K non-zeros each, with float16 columns c of a [D, C] data table. Building it
 * exercises the device's compiler (vector types, a data-dependent loop), running it checks the
 * device computes, and timing it ranks CPU runtimes by measurement (cpi_cl/opencl_probe.py).
 * global (R, C), any local size; no barriers, no local memory.
 */

__kernel void probe_contract(const int n_nnz, const int n_cols,
                             __global const int *index,
                             __global const float *weight,
                             __global const float16 *data,
                             __global float16 *out)
{
    const int r = get_global_id(0);
    const int c = get_global_id(1);
    float16 acc = (float16)(0.0f);
    for (int k = 0; k < n_nnz; ++k) {
        const int at = r * n_nnz + k;
        acc += weight[at] * data[index[at] * n_cols + c];
    }
    out[r * n_cols + c] = acc;
}
