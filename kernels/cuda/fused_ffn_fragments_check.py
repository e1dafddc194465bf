# Checks the fused FFN's index maps (fused_ffn.cu) without a GPU: one warp's 16 rows through the
# shared-memory layouts of the LN2 panel and of the fc1 / fc2 chunk slots (the cp.async copies),
# the ldmatrix.x4 row addresses, the reuse of fc1's accumulators as fc2's A fragments, the bias
# and ReLU columns, and the epilogue's (row, column) map, against plain products in float64.
# Run: python3 kernels/cuda/fused_ffn_fragments_check.py (prints the max error, ~1e-13, and "ok").
import numpy as np

CHUNK = 64
rng = np.random.default_rng(1)


def ldmatrix_x4(smem, row_address):
    # row_address[lane] = flat element index of the 8-element row that lane supplies (lanes 8i..8i+7:
    # matrix i). Returns regs[lane][i] = (lo, hi) pair: matrix i, row lane // 4, cols 2 (lane % 4), +1.
    regs = [[None] * 4 for _ in range(32)]
    for i in range(4):
        rows = [smem[row_address[8 * i + r]: row_address[8 * i + r] + 8] for r in range(8)]
        for lane in range(32):
            g, q = lane >> 2, lane & 3
            regs[lane][i] = rows[g][2 * q: 2 * q + 2]
    return regs


def mma(c, a, b0, b1):
    # c[lane] 4 floats; a[lane] 4 pairs; b0/b1[lane] pairs: mma.m16n8k16 row.col
    A = np.zeros((16, 16)); B = np.zeros((16, 8))
    for lane in range(32):
        g, q = lane >> 2, lane & 3
        A[g, 2 * q:2 * q + 2] = a[lane][0]; A[g + 8, 2 * q:2 * q + 2] = a[lane][1]
        A[g, 2 * q + 8:2 * q + 10] = a[lane][2]; A[g + 8, 2 * q + 8:2 * q + 10] = a[lane][3]
        B[2 * q:2 * q + 2, g] = b0[lane]; B[2 * q + 8:2 * q + 10, g] = b1[lane]
    D = A @ B
    for lane in range(32):
        g, q = lane >> 2, lane & 3
        c[lane][0] += D[g, 2 * q]; c[lane][1] += D[g, 2 * q + 1]
        c[lane][2] += D[g + 8, 2 * q]; c[lane][3] += D[g + 8, 2 * q + 1]


def warp_rows(panel_rows, fc1, fc1_bias, fc2, C, F):
    # The kernel's step 2 for one warp: panel_rows (16, C) are the LN2 rows already in bf16.
    panel_stride, fc2_stride = C + 8, CHUNK + 8
    panel = np.zeros(16 * panel_stride)
    for r in range(16):
        panel[r * panel_stride: r * panel_stride + C] = panel_rows[r]
    out = [[[0.0] * 4 for _ in range(32)] for _ in range(C // 8)]
    for chunk in range(F // CHUNK):
        s1 = np.zeros(CHUNK * panel_stride)
        s2 = np.zeros(C * fc2_stride)
        for i in range(CHUNK * (C // 8)):  # load_chunk's fc1 copies
            r, c = i // (C // 8), (i % (C // 8)) * 8
            s1[r * panel_stride + c: r * panel_stride + c + 8] = fc1[chunk * CHUNK + r, c:c + 8]
        for i in range(C * (CHUNK // 8)):  # and fc2's
            r, c = i // (CHUNK // 8), (i % (CHUNK // 8)) * 8
            s2[r * fc2_stride + c: r * fc2_stride + c + 8] = fc2[r, chunk * CHUNK + c: chunk * CHUNK + c + 8]

        def b_pair(tile, stride, n0, k0):
            addr = []
            for lane in range(32):
                m = lane >> 3
                addr.append((n0 + (m >> 1) * 8 + (lane & 7)) * stride + k0 + (m & 1) * 8)
            r = ldmatrix_x4(tile, addr)
            return [[r[l][i] for l in range(32)] for i in range(4)]

        h = [[[0.0] * 4 for _ in range(32)] for _ in range(8)]
        for ks in range(C // 16):
            a = ldmatrix_x4(panel, [(lane & 15) * panel_stride + ks * 16 + (lane >> 4) * 8 for lane in range(32)])
            for np_ in range(4):
                b = b_pair(s1, panel_stride, np_ * 16, ks * 16)
                mma(h[2 * np_], a, b[0], b[1])
                mma(h[2 * np_ + 1], a, b[2], b[3])
        hidden = [[[None] * 4 for _ in range(32)] for _ in range(4)]
        for nt in range(8):
            for lane in range(32):
                q = lane & 3
                f = chunk * CHUNK + nt * 8 + 2 * q
                b0, b1 = fc1_bias[f], fc1_bias[f + 1]
                lo = np.array([max(h[nt][lane][0] + b0, 0.0), max(h[nt][lane][1] + b1, 0.0)])
                hi = np.array([max(h[nt][lane][2] + b0, 0.0), max(h[nt][lane][3] + b1, 0.0)])
                hidden[nt // 2][lane][(nt % 2) * 2] = lo
                hidden[nt // 2][lane][(nt % 2) * 2 + 1] = hi
        for s in range(CHUNK // 16):
            for np_ in range(C // 16):
                b = b_pair(s2, fc2_stride, np_ * 16, s * 16)
                mma(out[2 * np_], hidden[s], b[0], b[1])
                mma(out[2 * np_ + 1], hidden[s], b[2], b[3])
    # Step 3's map: lane 4g + q holds rows g and g + 8, columns 8 nt + 2q and + 1.
    result = np.full((16, C), np.nan)
    for nt in range(C // 8):
        for lane in range(32):
            g, q = lane >> 2, lane & 3
            c = nt * 8 + 2 * q
            result[g, c:c + 2] = out[nt][lane][0:2]
            result[g + 8, c:c + 2] = out[nt][lane][2:4]
    return result


def main():
    worst = 0.0
    for C, F in ((128, 128), (256, 64)):
        rows = rng.normal(size=(16, C))
        fc1 = rng.normal(size=(F, C)) * 0.1
        fc1_bias = rng.normal(size=F) * 0.1
        fc2 = rng.normal(size=(C, F)) * 0.1
        got = warp_rows(rows, fc1, fc1_bias, fc2, C, F)
        want = np.maximum(rows @ fc1.T + fc1_bias, 0.0) @ fc2.T
        assert not np.isnan(got).any(), "an output element was never written"
        error = np.abs(got - want).max()
        print(f"C {C}, F {F}: max error {error:.2e}")
        worst = max(worst, error)
    assert worst < 1e-10, worst
    print("ok")


if __name__ == "__main__":
    main()
