// Fused multi-head self-attention: qkv (B, T, 3C) -> out (B, T, C), softmax(Q K^T / sqrt(D)) V
// per head with an online softmax in registers, so the T x T scores never reach device memory.
// bf16 runs on the tensor cores (mma.sync m16n8k16, float32 accumulation), float32 on the CUDA
// cores. Pairs with cpu_ops::attention.
#pragma once

#include <cuda_runtime.h>

namespace riskstar::cuda {

// Head width D = channels / heads must be at most 256.
template <typename Scalar>
void launch_attention(const Scalar* qkv, int batch, int tokens, int channels, int heads,
                      Scalar* out, cudaStream_t stream);

// Small bf16 grids (a single query) on the split-key kernel (each warp a share of the keys,
// merged in a fixed order) or on the one-warp kernel. On unless RISKSTAR_CUDA_SPLIT_ATTENTION=0:
// on an H100 it took paper bf16 batch 1 from 444 to 367 us end to end (bench/HISTORY.md, v6).
// Process-wide; set it before launching, not while kernels are being enqueued on other threads.
void set_split_attention(bool enabled);
bool split_attention_enabled();

// Large bf16 grids (many queries) on the resident kernel: one block per (query, head) with the
// whole sequence's K and V in shared memory, where they fit; else the shared-tile kernel. On
// unless RISKSTAR_CUDA_RESIDENT_ATTENTION=0 (2-7% faster for the compact models at 64-4096
// queries on an H200; bench/HISTORY.md "v9 and v10 measured"). Process-wide, like
// set_split_attention.
void set_resident_attention(bool enabled);
bool resident_attention_enabled();

// How the resident kernel computes the softmax (bench/HISTORY.md v11). classic: the v9 kernel's
// online softmax. lean: one FMA and one ex2.approx.ftz per score, the row sums on the tensor
// cores, no key mask on full tiles, the accumulators rescaled only when a row's max outgrew its
// offset by a headroom (v16). lean_packed_exp: lean with the exponent of bf16 pairs (half the
// MUFU ops, the exponent's argument rounded to bf16). bounded: lean's P, offset not by a running
// max but by a bound on each row's scores (|q| times the head's largest |k|, Cauchy-Schwarz), so
// the tiles need no max, no shuffles and no rescale; a row group whose bound proves too loose for
// float32 runs again on the lean path (v26). bounded unless RISKSTAR_ATTENTION_SOFTMAX=classic,
// lean or packed at start-up (bounded measured fastest on an H100, 0.8-2.2% a compact pass over
// lean, v26; a share of the exponents as a polynomial on the FMA pipe measured slower at every
// share, "v21 measured"). Process-wide, like set_split_attention.
enum class ResidentSoftmax { classic, lean, lean_packed_exp, bounded };
void set_resident_softmax(ResidentSoftmax path);
ResidentSoftmax resident_softmax();

}  // namespace riskstar::cuda
