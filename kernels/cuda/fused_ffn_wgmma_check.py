# Checks the warpgroup fused FFN's index maps (fused_ffn_wgmma_kernel, fused_ffn.cu) without a GPU:
# the core-matrix layouts the 16-byte copies build (load_tile, the attention panel's loop), the
# LN2 panel's store map, every descriptor's start address and leading / stride offsets, the
# projection's output pieces, the fc1 accumulators reused as fc2's register A fragments, against
# plain products in float64. wgmma itself is modelled as the PTX ISA describes it: a K-major
# operand without swizzle is 8 x 8 core matrices of 8 rows x 16 contiguous bytes, the leading
# byte offset between core matrices adjacent along K, the stride byte offset between those
# adjacent along M or N; accumulators and register A fragments in the mma.m16n8k16 layouts, warp w
# of the warpgroup owning rows 16 w .. 16 w + 15.
# Run: python3 kernels/cuda/fused_ffn_wgmma_check.py (prints the max errors, ~1e-13, and "ok").
import numpy as np

CHUNK, GROUP_ROWS, BLOCK_ROWS, PROJ_COLUMNS = 64, 64, 128, 128
rng = np.random.default_rng(3)


def core_matrix_offset(row, k, rows):  # the kernel's function, element units
    return ((k >> 3) * (rows >> 3) + (row >> 3)) * 64 + (row & 7) * 8 + (k & 7)


def load_tile(smem, tile, source, rows, depth):  # the kernel's load_tile (all 256 threads' copies)
    for i in range(rows * (depth // 8)):
        row_in_group, k_group = i & 7, (i >> 3) % (depth // 8)
        row = ((i >> 3) // (depth // 8)) * 8 + row_in_group
        at = tile + core_matrix_offset(row, k_group * 8, rows)
        smem[at:at + 8] = source[row, k_group * 8:k_group * 8 + 8]


def operand(smem, start, leading_bytes, stride_bytes, rows):
    # What a descriptor hands one k16 instruction: (rows, 16), K-major, no swizzle.
    m = np.zeros((rows, 16))
    for r in range(rows):
        for k in range(16):
            m[r, k] = smem[start + (k // 8) * leading_bytes // 2 + (r // 8) * stride_bytes // 2 +
                           (r % 8) * 8 + k % 8]
    return m


def accumulator_matrix(d):  # d[warp][lane][tile][e] -> (64, 8 tiles)
    tiles = len(d[0][0])
    m = np.zeros((64, 8 * tiles))
    for w in range(4):
        for lane in range(32):
            g, q = lane // 4, lane % 4
            for j in range(tiles):
                for e in range(4):
                    m[16 * w + g + 8 * (e // 2), 8 * j + 2 * q + e % 2] = d[w][lane][j][e]
    return m


def scatter(m, d, tile0):  # (64, 64) product -> the accumulator registers of tiles tile0 .. + 7
    for w in range(4):
        for lane in range(32):
            g, q = lane // 4, lane % 4
            for j in range(8):
                for e in range(4):
                    d[w][lane][tile0 + j][e] = m[16 * w + g + 8 * (e // 2), 8 * j + 2 * q + e % 2]


def wgmma_ss(d, tile0, smem, a, b, accumulate):  # a, b: (start, leading, stride)
    product = operand(smem, *a, 64) @ operand(smem, *b, 64).T
    if accumulate:
        product += accumulator_matrix([[lane[tile0:tile0 + 8] for lane in w] for w in d])
    scatter(product, d, tile0)


def wgmma_rs(d, tile0, fragments, smem, b):  # fragments[warp][lane] = 4 registers of 2 values
    a = np.zeros((64, 16))
    for w in range(4):
        for lane in range(32):
            g, q = lane // 4, lane % 4
            for i in range(4):
                row, k = 16 * w + g + (i & 1) * 8, 2 * q + (i >> 1) * 8
                a[row, k], a[row, k + 1] = fragments[w][lane][i]
    product = a @ operand(smem, *b, 64).T
    product += accumulator_matrix([[lane[tile0:tile0 + 8] for lane in w] for w in d])
    scatter(product, d, tile0)


def warpgroup(C, F, projection):
    # One warpgroup (the block's second: rows 64..127 of the panel) through the kernel's step 2.
    group = 1
    x_rows = rng.standard_normal((BLOCK_ROWS, C))  # LN2 rows (no projection) or attention rows
    fc1, fc1_bias = rng.standard_normal((F, C)), rng.standard_normal(F)
    fc2 = rng.standard_normal((C, F))
    proj = rng.standard_normal((C, C))
    stage = 2 * CHUNK * C
    smem = np.full(BLOCK_ROWS * C + stage, np.nan)
    panel, slot = 0, BLOCK_ROWS * C
    group_panel = panel + group * GROUP_ROWS * C
    if projection:  # the attention panel's copy loop
        for i in range(BLOCK_ROWS * (C // 8)):
            row_in_group, k_group = i & 7, (i >> 3) % (C // 8)
            row = ((i >> 3) // (C // 8)) * 8 + row_in_group
            at = (panel + (row // GROUP_ROWS) * GROUP_ROWS * C +
                  core_matrix_offset(row % GROUP_ROWS, k_group * 8, GROUP_ROWS))
            smem[at:at + 8] = x_rows[row, k_group * 8:k_group * 8 + 8]
    else:  # normalise_warp_rows' panel_offset, warp by warp
        for warp in range(4 * group, 4 * group + 4):
            for r in range(16):
                for c in range(C):
                    smem[group_panel + core_matrix_offset((warp % 4) * 16 + r, c, GROUP_ROWS)] = \
                        x_rows[warp * 16 + r, c]
    mine = x_rows[group * GROUP_ROWS:(group + 1) * GROUP_ROWS]
    out = [[[[0.0] * 4 for _ in range(C // 8)] for _ in range(32)] for _ in range(4)]
    a_desc = lambda ks: (group_panel + ks * 2 * (GROUP_ROWS // 8) * 64, GROUP_ROWS * 16, 128)
    errors = []
    if projection:
        for pc in range(C // PROJ_COLUMNS):
            smem[slot:] = np.nan
            load_tile(smem, slot, proj[pc * PROJ_COLUMNS:(pc + 1) * PROJ_COLUMNS], PROJ_COLUMNS, C)
            for ks in range(C // 16):
                for p in range(PROJ_COLUMNS // 64):
                    b = (slot + ks * 2 * (PROJ_COLUMNS // 8) * 64 + p * 8 * 64, PROJ_COLUMNS * 16, 128)
                    wgmma_ss(out, 8 * (2 * pc + p), smem, a_desc(ks), b, ks > 0)
        errors.append(np.abs(accumulator_matrix(out) - mine @ proj.T).max())
        return errors  # the FFN after it reads the LN2 panel, checked by the other case
    for chunk in range(F // CHUNK):
        smem[slot:] = np.nan
        load_tile(smem, slot, fc1[chunk * CHUNK:(chunk + 1) * CHUNK], CHUNK, C)
        load_tile(smem, slot + CHUNK * C, fc2[:, chunk * CHUNK:(chunk + 1) * CHUNK], C, CHUNK)
        h = [[[[0.0] * 4 for _ in range(8)] for _ in range(32)] for _ in range(4)]
        for ks in range(C // 16):
            wgmma_ss(h, 0, smem, a_desc(ks), (slot + ks * 2 * (CHUNK // 8) * 64, CHUNK * 16, 128),
                     ks > 0)
        # hidden_fragments: tile 2s gives a0 (row g) and a1 (row g + 8), tile 2s + 1 a2 and a3.
        hidden = [[[None] * 4 for _ in range(32)] for _ in range(4)]
        for w in range(4):
            for lane in range(32):
                q = lane % 4
                regs = [[None] * 4 for _ in range(4)]
                for nt in range(8):
                    b0, b1 = fc1_bias[chunk * CHUNK + nt * 8 + 2 * q: chunk * CHUNK + nt * 8 + 2 * q + 2]
                    v = h[w][lane][nt]
                    regs[nt // 2][(nt % 2) * 2] = (max(v[0] + b0, 0.0), max(v[1] + b1, 0.0))
                    regs[nt // 2][(nt % 2) * 2 + 1] = (max(v[2] + b0, 0.0), max(v[3] + b1, 0.0))
                hidden[w][lane] = regs
        for s in range(CHUNK // 16):
            for p in range(C // 64):
                b = (slot + CHUNK * C + s * 2 * (C // 8) * 64 + p * 8 * 64, C * 16, 128)
                wgmma_rs(out, 8 * p, [[hidden[w][lane][s] for lane in range(32)] for w in range(4)],
                         smem, b)
    expected = np.maximum(mine @ fc1.T + fc1_bias, 0.0) @ fc2.T
    errors.append(np.abs(accumulator_matrix(out) - expected).max() / np.abs(expected).max())
    return errors


for C, F, projection in [(128, 128, False), (256, 128, False), (128, 64, True)]:
    error = max(warpgroup(C, F, projection))
    print(f"C {C}, F {F}, {'projection' if projection else 'FFN'}: max error {error:.2e}")
    assert np.isfinite(error) and error < 1e-9, error  # NaN: a read of shared memory never written
print("ok")
