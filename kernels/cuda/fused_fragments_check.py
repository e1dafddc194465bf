# Checks the fused kernel's fragment index maps (fused_compact.cu: permuted contraction in warp_gemm,
# permuted keys and P V in attention_rows) against plain numpy products, with the exact register layouts of
# mma.m16n8k16. No GPU needed: python3 kernels/cuda/fused_fragments_check.py (prints two max errors ~1e-14, then ok).
import numpy as np
rng = np.random.default_rng(0)

def mma(c, a_regs, b_regs):
    # a_regs[lane] = 4 regs each (lo, hi) element pairs; b_regs[lane] = 2 regs; c[lane] = 4 floats
    A = np.zeros((16, 16)); B = np.zeros((16, 8))
    for lane in range(32):
        g, q = lane >> 2, lane & 3
        r = a_regs[lane]
        A[g, 2*q:2*q+2] = r[0]; A[g+8, 2*q:2*q+2] = r[1]
        A[g, 2*q+8:2*q+10] = r[2]; A[g+8, 2*q+8:2*q+10] = r[3]
        b = b_regs[lane]
        B[2*q:2*q+2, g] = b[0]; B[2*q+8:2*q+10, g] = b[1]
    C = A @ B
    for lane in range(32):
        g, q = lane >> 2, lane & 3
        c[lane][0] += C[g, 2*q]; c[lane][1] += C[g, 2*q+1]
        c[lane][2] += C[g+8, 2*q]; c[lane][3] += C[g+8, 2*q+1]

def u4(vec8):  # a 16-byte load of 8 bf16 -> 4 regs of pairs
    return [vec8[0:2], vec8[2:4], vec8[4:6], vec8[6:8]]

def gemm(A, W):  # A (16, K), W (N, K): one warp, strips of 16 columns (NT = 2)
    K = A.shape[1]; N = W.shape[0]
    out = np.zeros((16, N))
    for strip in range(N // 16):
        acc = [[[0.0]*4 for _ in range(32)] for t in range(2)]
        for chunk in range(K // 32):
            lo = [u4(A[l >> 2, chunk*32 + 8*(l & 3): chunk*32 + 8*(l & 3) + 8]) for l in range(32)]
            hi = [u4(A[(l >> 2) + 8, chunk*32 + 8*(l & 3): chunk*32 + 8*(l & 3) + 8]) for l in range(32)]
            for t in range(2):
                ring = [u4(W[strip*16 + t*8 + (l >> 2), chunk*32 + 8*(l & 3): chunk*32 + 8*(l & 3) + 8]) for l in range(32)]
                mma(acc[t], [[lo[l][0], hi[l][0], lo[l][1], hi[l][1]] for l in range(32)], [[ring[l][0], ring[l][1]] for l in range(32)])
                mma(acc[t], [[lo[l][2], hi[l][2], lo[l][3], hi[l][3]] for l in range(32)], [[ring[l][2], ring[l][3]] for l in range(32)])
        for t in range(2):
            for l in range(32):
                g, q = l >> 2, l & 3
                col = strip*16 + t*8 + 2*q
                out[g, col:col+2] = acc[t][l][0:2]; out[g+8, col:col+2] = acc[t][l][2:4]
    return out

A = rng.standard_normal((16, 64)); W = rng.standard_normal((48, 64))
gemm_error = np.abs(gemm(A, W) - A @ W.T).max()
print("gemm err", gemm_error)

def attention(Q, K, V, scale):  # Q (16, D), K, V (T, D): one warp over all keys, D = 32
    T, D = K.shape
    Vt = V.T
    acc = [[[0.0]*4 for _ in range(32)] for n in range(D // 8)]
    mx = [[-np.inf]*2 for _ in range(32)]; sm = [[0.0]*2 for _ in range(32)]
    qa = []
    for c in range(D // 32):
        lo = [u4(Q[l >> 2, c*32 + 8*(l & 3): c*32 + 8*(l & 3) + 8]) for l in range(32)]
        hi = [u4(Q[(l >> 2) + 8, c*32 + 8*(l & 3): c*32 + 8*(l & 3) + 8]) for l in range(32)]
        qa.append(([[lo[l][0], hi[l][0], lo[l][1], hi[l][1]] for l in range(32)],
                   [[lo[l][2], hi[l][2], lo[l][3], hi[l][3]] for l in range(32)]))
    for b0 in range(0, T, 32):
        s = [[[0.0]*4 for _ in range(32)] for j in range(4)]
        for j in range(4):
            for c in range(D // 32):
                kf = [u4(K[b0 + 8*((l >> 2) >> 1) + 2*j + ((l >> 2) & 1), c*32 + 8*(l & 3): c*32 + 8*(l & 3) + 8]) for l in range(32)]
                mma(s[j], qa[c][0], [[kf[l][0], kf[l][1]] for l in range(32)])
                mma(s[j], qa[c][1], [[kf[l][2], kf[l][3]] for l in range(32)])
        # online softmax per lane (quad max)
        tmax = [[max([mx[l][r]] + [s[j][l][e]*scale for j in range(4) for e in range(4) if (e >> 1) == r]) for r in range(2)] for l in range(32)]
        for l in range(32):  # quad reduce
            base = l & ~3
            for r in range(2): tmax[l][r] = max(tmax[base + i][r] for i in range(4))
        P = [[[0.0]*4 for _ in range(32)] for j in range(4)]
        for l in range(32):
            for r in range(2):
                resc = np.exp(mx[l][r] - tmax[l][r]); mx[l][r] = tmax[l][r]; sm[l][r] *= resc
                for n in range(D // 8):
                    for e in range(4):
                        if e >> 1 == r: acc[n][l][e] *= resc
            for j in range(4):
                for e in range(4):
                    P[j][l][e] = np.exp(s[j][l][e]*scale - mx[l][e >> 1]); sm[l][e >> 1] += P[j][l][e]
        for ks in range(2):
            pa = [[np.array(P[2*ks][l][0:2]), np.array(P[2*ks][l][2:4]), np.array(P[2*ks+1][l][0:2]), np.array(P[2*ks+1][l][2:4])] for l in range(32)]
            for n in range(D // 8):
                vf = [u4(Vt[n*8 + (l >> 2), b0 + 8*(l & 3): b0 + 8*(l & 3) + 8]) for l in range(32)]
                mma(acc[n], pa, [[vf[l][2*ks], vf[l][2*ks+1]] for l in range(32)])
    out = np.zeros((16, D))
    for l in range(32):
        g, q = l >> 2, l & 3
        base = l & ~3
        tot = [sum(sm[base + i][r] for i in range(4)) for r in range(2)]
        for n in range(D // 8):
            out[g, n*8 + 2*q: n*8 + 2*q + 2] = np.array(acc[n][l][0:2]) / tot[0]
            out[g+8, n*8 + 2*q: n*8 + 2*q + 2] = np.array(acc[n][l][2:4]) / tot[1]
    return out

D, T = 32, 64
Q = rng.standard_normal((16, D)); K = rng.standard_normal((T, D)); V = rng.standard_normal((T, D))
scale = 1 / np.sqrt(D)
S = Q @ K.T * scale; Pm = np.exp(S - S.max(1, keepdims=True)); Pm /= Pm.sum(1, keepdims=True)
attention_error = np.abs(attention(Q, K, V, scale) - Pm @ V).max()
print("attention err", attention_error)
assert gemm_error < 1e-9 and attention_error < 1e-9, (gemm_error, attention_error)
print("ok")
