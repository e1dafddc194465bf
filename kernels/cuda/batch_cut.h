// How CudaTransformer cuts a batch into passes (chunks) for its lanes. Plain C++, so that the rule
// is tested where no GPU is present (tests/test_cuda_transformer.cpp, BatchCut.*).
#pragma once

#include <algorithm>

namespace riskstar::cuda {

// A batch that one pass holds but whose halves have at least this many token rows runs as one
// chunk a lane (where the engine has two or more): each half's kernels still fill the card, and
// the other lane's kernels fill their tails. On an H100 (bench/HISTORY.md "v20") halves of 256
// queries of 256 tokens made 512 queries 8.4-9.2% faster for compact-128, 0.8-1.3% for
// compact-256 and 2.5-3.3% for the paper's model, and halves of 2048 moved 4096 queries by -0.6%
// to +1.6%, while halves of 32 queries made 64 of the compact models 10-27% slower.
constexpr long kMinLaneRows = 65536;

struct BatchCut {
  int chunk_queries = 1;  // queries in every chunk but the last, which may be shorter
  int chunks = 0;
};

// Into chunks of pass_queries (the last one shorter) where the batch is larger than that; else,
// with more than one lane, into up to as many parts as there are lanes, each of at least
// kMinLaneRows token rows (ceil(batch / parts) queries, the last one shorter); else one chunk.
// An empty batch has no chunks.
inline BatchCut cut_batch(int batch, int pass_queries, int lanes, int tokens) {
  BatchCut cut;
  if (batch <= 0) return cut;
  cut.chunk_queries = pass_queries;
  if (batch <= pass_queries) {
    const long rows = static_cast<long>(batch) * tokens;
    const long parts = std::max<long>(1, std::min<long>(lanes, rows / kMinLaneRows));
    cut.chunk_queries = static_cast<int>((batch + parts - 1) / parts);
  }
  cut.chunks = (batch + cut.chunk_queries - 1) / cut.chunk_queries;
  return cut;
}

}  // namespace riskstar::cuda
