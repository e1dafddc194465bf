# Checks the row GEMM's index maps (row_gemm.cu) without a GPU: the shared-memory tile layouts, the
# ldmatrix.x4 row addresses each lane supplies, the mma.m16n8k16 fragment registers they produce,
# the accumulator -> output (row, column) map of the epilogue, and the cp.async group bookkeeping of
# the 4-stage ring (every tile has landed before it is read, no stage is refilled while in use).
# Run: python3 kernels/cuda/row_gemm_fragments_check.py (prints the max errors, ~1e-13, and "ok").
import numpy as np

rng = np.random.default_rng(0)
K_TILE, STAGES, STRIDE = 64, 4, 64 + 8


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


def block_tile(A, W, row0, col0, BM, BN, layernorm):
    # One block's (BM, BN) output tile, computed as the kernel does (A already bf16-exact values).
    K = A.shape[1]
    WM, WN = BM // 2, BN // 2
    MT, NT = WM // 16, WN // 8
    out = np.full((BM, BN), np.nan)
    panel_stride = K + 8
    panel = np.zeros(BM * panel_stride)  # the LayerNorm variant's (BM, K + 8) panel
    for r in range(BM):
        panel[r * panel_stride: r * panel_stride + K] = A[row0 + r]
    for warp in range(4):
        warp_row, warp_col = (warp >> 1) * WM, (warp & 1) * WN
        acc = [[[[0.0] * 4 for _ in range(32)] for _ in range(NT)] for _ in range(MT)]
        for tile in range(K // K_TILE):
            wt = np.zeros(BN * STRIDE); at = np.zeros(BM * STRIDE)
            for r in range(BN):  # cp.async chunks: row r, columns c..c+7
                for c in range(0, K_TILE, 8):
                    wt[r * STRIDE + c: r * STRIDE + c + 8] = W[col0 + r, tile * K_TILE + c: tile * K_TILE + c + 8]
            for r in range(BM):
                for c in range(0, K_TILE, 8):
                    at[r * STRIDE + c: r * STRIDE + c + 8] = A[row0 + r, tile * K_TILE + c: tile * K_TILE + c + 8]
            if layernorm:
                a_smem, a_base, a_stride = panel, tile * K_TILE, panel_stride
            else:
                a_smem, a_base, a_stride = at, 0, STRIDE
            for ks in range(K_TILE // 16):
                a = []
                for mt in range(MT):
                    addr = [a_base + (warp_row + mt * 16 + (lane & 15)) * a_stride + ks * 16 + (lane >> 4) * 8 for lane in range(32)]
                    a.append(ldmatrix_x4(a_smem, addr))
                b = [None] * NT
                for np_ in range(NT // 2):
                    addr = []
                    for lane in range(32):
                        m = lane >> 3
                        addr.append((warp_col + np_ * 16 + (m >> 1) * 8 + (lane & 7)) * STRIDE + ks * 16 + (m & 1) * 8)
                    r = ldmatrix_x4(wt, addr)
                    b[2 * np_] = ([r[l][0] for l in range(32)], [r[l][1] for l in range(32)])
                    b[2 * np_ + 1] = ([r[l][2] for l in range(32)], [r[l][3] for l in range(32)])
                for mt in range(MT):
                    for nt in range(NT):
                        mma(acc[mt][nt], a[mt], b[nt][0], b[nt][1])
        for mt in range(MT):
            for nt in range(NT):
                for lane in range(32):
                    g, q = lane >> 2, lane & 3
                    col = warp_col + nt * 8 + 2 * q
                    for half in range(2):
                        row = warp_row + mt * 16 + g + half * 8
                        assert np.isnan(out[row, col]) and np.isnan(out[row, col + 1]), "written twice"
                        out[row, col] = acc[mt][nt][lane][2 * half]
                        out[row, col + 1] = acc[mt][nt][lane][2 * half + 1]
    return out


def check_tiles():
    worst = 0.0
    for BM, BN in [(64, 64), (32, 64), (32, 32)]:
        for K in (64, 128):
            rows, N = 2 * BM, 2 * BN
            A = rng.standard_normal((rows, K)); W = rng.standard_normal((N, K))
            ref = A @ W.T
            for layernorm in (False, True):
                out = np.zeros((rows, N))
                for by in range(rows // BM):
                    for bx in range(N // BN):
                        out[by * BM:(by + 1) * BM, bx * BN:(bx + 1) * BN] = block_tile(A, W, by * BM, bx * BN, BM, BN, layernorm)
                worst = max(worst, np.abs(out - ref).max())
    return worst


def check_bank_conflicts():
    # ldmatrix: each 8-lane phase reads 8 rows of 16 bytes; distinct 4-bank groups = conflict-free.
    for stride_elements in [STRIDE] + [k + 8 for k in (64, 128, 256, 512)]:
        words = stride_elements // 2
        banks = {(r * words) % 32 // 4 for r in range(8)}
        assert len(banks) == 8, stride_elements


def check_pipeline(tiles_k, layernorm):
    # cp.async groups: a list of sets of (stage, tile, operand) loads; wait_group(n) completes all
    # but the n most recent groups. Replays the kernel's issue order.
    groups, landed, pending = [], set(), set()
    def commit():
        groups.append(set(pending)); pending.clear()
    def wait(n):
        for g in groups[:len(groups) - n] if n else groups:
            landed.update(g)
    for s in range(STAGES - 1):
        if s < tiles_k: pending.add((s, s, 'w'))
    commit()
    if layernorm:
        pending.add('x'); commit(); wait(0)
        assert 'x' in landed
    else:
        for s in range(STAGES - 1):
            if s < tiles_k: pending.add((s, s, 'a'))
            commit()
    in_stage = {}  # stage -> tile currently held
    for s in range(min(STAGES - 1, tiles_k)): in_stage[s] = s
    for tile in range(tiles_k):
        nxt = tile + STAGES - 1
        if nxt < tiles_k:
            stage = nxt % STAGES
            # the stage refilled was last read at iteration tile - 1 (finished: __syncthreads)
            assert in_stage.get(stage, -1) <= tile - 1, (tile, stage)
            in_stage[stage] = nxt
            pending.add((stage, nxt, 'w'))
            if not layernorm: pending.add((stage, nxt, 'a'))
        commit()
        wait(STAGES - 1)
        stage = tile % STAGES
        assert in_stage[stage] == tile
        assert (stage, tile, 'w') in landed, (tile, 'weights not landed')
        if not layernorm: assert (stage, tile, 'a') in landed, (tile, 'A not landed')


if __name__ == "__main__":
    error = check_tiles()
    check_bank_conflicts()
    for tiles_k in range(1, 70):
        for layernorm in (False, True):
            check_pipeline(tiles_k, layernorm)
    print(f"tiles max error {error:.2e}")
    assert error < 1e-9
    print("ok")
